"""From (instruction, scan, viewpoint, heading) to a :class:`BrainInput`: what a brain observes.

The heading is snapped to ``HEADING_BIN_DEG`` (30 deg, the spacing of the 36 views) before the angle
features and the candidate directions are computed, so a brain's output is a function of
(instruction, viewpoint, heading bin) only: exactly what the embedding cache keys on.

``Observer(view_captions=True)`` (a brain with ``brain.view_captions``) also reads, per candidate, the BLIP
caption of the view toward it: the views as text, which a pretrained LM reads in its prompt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..data.features import FeatureFile
from ..data.root import DatasetRoot
from ..data.views import GlobalCaptions
from .brain import BrainInput
from .directions import DIRECTIONS, candidates, snap_heading, view_angles


@dataclass
class Sample:
    """One brain query (and its target when training)."""

    instruction: str
    scan: str
    viewpoint: str
    heading: float
    target: str | None = None


class Observer:
    """Builds brain batches from a dataset root's graphs and a feature file (preloaded in memory).

    Args:
        view_captions: also give each candidate the caption of the view toward it
            (``BrainInput.candidate_captions``, from :class:`~textdreamer.data.views.GlobalCaptions`).
    """

    def __init__(self, root: DatasetRoot, features: FeatureFile, view_captions: bool = False):
        self.root, self.features = root, features
        self.features.preload()
        self.captions = GlobalCaptions(root) if view_captions else None

    @classmethod
    def for_brain(cls, root: DatasetRoot, features: FeatureFile, cfg) -> Observer:
        """The Observer a brain of config ``cfg`` (a BrainConfig) reads its inputs from."""
        return cls(root, features, view_captions=cfg.view_captions)

    @property
    def feature_dim(self) -> int:
        return self.features.dim

    def directions(self, scan: str, vp: str, heading: float) -> list[str]:
        """Direction words of the candidates at the snapped heading (the imagination prompt)."""
        return self._candidates(scan, vp, heading)[0]

    def view_dirs(self, scan: str, vp: str, heading: float) -> np.ndarray:
        """[36] 1 + DIRECTIONS index of the candidate each view points at (0: no candidate)."""
        return self._candidates(scan, vp, heading)[1]

    def _candidates(self, scan: str, vp: str, heading: float) -> tuple[list[str], np.ndarray, list[int]]:
        """(direction words of the candidates, [36] view markers, the view toward each candidate), from one
        walk over the candidates."""
        g = self.root.graph(scan)
        marks = np.zeros(36, dtype=np.int64)
        words, views = [], []
        for nb, word in candidates(g, vp, snap_heading(heading)):
            views.append(g.candidate_view(vp, nb))
            marks[views[-1]] = 1 + DIRECTIONS.index(word)
            words.append(word)
        return words, marks, views

    def batch(self, samples: list[Sample]) -> BrainInput:
        """BrainInput of B samples: views [B, 36, D], angles [B, 36, 4], view_dirs [B, 36] (and, with
        ``view_captions``, each candidate's view caption)."""
        views = np.stack([self.features.get(s.scan, s.viewpoint) for s in samples])
        angles = np.stack([view_angles(snap_heading(s.heading)) for s in samples])
        targets = [s.target for s in samples] if all(s.target is not None for s in samples) else None
        cands = [self._candidates(s.scan, s.viewpoint, s.heading) for s in samples]
        return BrainInput(
            instructions=[s.instruction for s in samples],
            views=torch.from_numpy(views),
            angles=torch.from_numpy(angles),
            candidates=[words for words, _, _ in cands],
            targets=targets,
            view_dirs=torch.from_numpy(np.stack([marks for _, marks, _ in cands])),
            candidate_captions=None
            if self.captions is None
            else [[self.captions(s.scan, s.viewpoint, ix) for ix in c[2]] for s, c in zip(samples, cands)],
        )


def instruction_groups(samples: list[Sample]) -> list[np.ndarray]:
    """Indices of the samples of each instruction, in first-seen order."""
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(samples):
        groups.setdefault(s.instruction, []).append(i)
    return [np.array(g) for g in groups.values()]


def grouped_order(groups: list[np.ndarray], k: int, rng: np.random.Generator) -> np.ndarray:
    """An epoch's order of runs of at most ``k`` records of one instruction (``brain.records_per_instruction``):
    each instruction's records shuffled and cut into runs, the runs shuffled; every record once."""
    runs = [g[i : i + k] for g in groups for g in [rng.permutation(g)] for i in range(0, len(g), k)]
    return np.concatenate([runs[i] for i in rng.permutation(len(runs))])
