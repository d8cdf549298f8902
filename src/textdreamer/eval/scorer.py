"""The reference scorer: validate predicted trajectories of a split and compute its metrics.

``score`` checks every prediction (known instr_id, non-empty, known viewpoints, starts at the episode
start, each step a stay or a graph edge) and raises a one-line DataError naming the source file and the
instr_id; missing instr_ids are an error unless ``allow_partial``. Metrics are in ``metrics.py``.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from ..data.annotations import Episode, annotation_file
from ..data.root import DatasetRoot
from ..errors import DataError
from .leaderboard import read_leaderboard, viewpoints
from .metrics import episode_metrics, summarize

MAX_LISTED = 5  # how many missing instr_ids an error message names


def _check_trajectory(root: DatasetRoot, ep: Episode, vps: Sequence[str], source: str) -> list[int]:
    """Node indices [T] of a validated prediction; DataError naming ``source`` and the instr_id."""
    where = f"instr_id {ep.instr_id}"
    if not isinstance(vps, (list, tuple)) or len(vps) == 0:
        raise DataError(source, where, "empty trajectory")
    g = root.graph(ep.scan)
    ix = []
    for t, vp in enumerate(vps):
        if vp not in g:
            raise DataError(
                source, f"{where}.trajectory[{t}]", f"viewpoint {vp} is not an included viewpoint of scan {ep.scan}"
            )
        ix.append(g.idx(vp))
    if vps[0] != ep.start:
        raise DataError(
            source, f"{where}.trajectory[0]", f"trajectory starts at {vps[0]}, not at the episode start {ep.start}"
        )
    for t in range(1, len(vps)):
        if vps[t] != vps[t - 1] and not g.is_edge(vps[t - 1], vps[t]):
            raise DataError(
                source,
                f"{where}.trajectory[{t}]",
                f"step {vps[t - 1]} -> {vps[t]} is neither a stay nor an edge of scan {ep.scan}",
            )
    return ix


def _reverie_goals(root: DatasetRoot, ep: Episode, cache: dict[str, dict[str, list[int]]], file: Path) -> list[int]:
    """Nodes of ep.scan from which the target object ``ep.obj_id`` is visible (REVERIE BBoxes)."""
    if not root.bboxes:
        raise DataError(root.bboxes_file, None, "missing or empty: needed to score REVERIE")
    if ep.scan not in cache:
        g, index = root.graph(ep.scan), {}
        for i, vp in enumerate(g.viewpoints):
            for obj in root.bboxes.get(f"{ep.scan}_{vp}", {}):
                index.setdefault(str(obj), []).append(i)
        cache[ep.scan] = index
    goals = cache[ep.scan].get(str(ep.obj_id))
    if not goals:
        raise DataError(
            file, f"instr_id {ep.instr_id}", f"object {ep.obj_id} is visible from no viewpoint of scan {ep.scan}"
        )
    return goals


def score(
    root: DatasetRoot,
    dataset: str,
    split: str,
    predictions: Mapping[str, Sequence[str]],
    allow_partial: bool = False,
    source: str = "<preds>",
) -> tuple[dict, dict[str, dict]]:
    """Score ``{instr_id: [vp, ...]}`` on ``dataset``/``split`` of ``root``.

    Returns:
        summary: means with SR OSR SPL nDTW sDTW CLS in percent, TL NE in metres, and ``episodes``.
        per_episode: ``{instr_id: {TL, NE, SR, OSR, SPL, nDTW, sDTW, CLS}}`` (fractions), in the
            order of ``predictions``.
    """
    file = annotation_file(root.path, dataset, split)
    episodes = {ep.instr_id: ep for ep in root.episodes(dataset, split)}
    if not any(ep.has_goal for ep in episodes.values()):
        raise DataError(file, None, f"{dataset} {split} has no goals (a test split): it cannot be scored locally")
    reverie = dataset.startswith("REVERIE")
    goal_cache: dict[str, dict[str, list[int]]] = {}
    per_episode: dict[str, dict] = {}
    for iid, vps in predictions.items():
        ep = episodes.get(iid)
        if ep is None:
            raise DataError(source, f"instr_id {iid}", f"not an episode of {dataset} {split}")
        if not ep.has_goal:
            raise DataError(file, f"instr_id {iid}", "episode has no goal: it cannot be scored")
        pred = _check_trajectory(root, ep, vps, source)
        g = root.graph(ep.scan)
        ref = [g.idx(vp) for vp in ep.path]
        goals = _reverie_goals(root, ep, goal_cache, file) if reverie else None
        per_episode[iid] = episode_metrics(g, pred, ref, goals)
    missing = [iid for iid in episodes if iid not in predictions]
    if missing:
        listed = ", ".join(missing[:MAX_LISTED]) + (", ..." if len(missing) > MAX_LISTED else "")
        what = f"{len(missing)} of {len(episodes)} instr_ids of {dataset} {split} have no prediction ({listed})"
        if not allow_partial:
            raise DataError(source, None, f"{what}; pass --allow-partial to score only those present")
        print(f"textdreamer: warning: {source}: {what}; scoring the {len(per_episode)} present", file=sys.stderr)
    if not per_episode:
        raise DataError(source, None, "no predictions to score")
    return summarize(per_episode.values()), per_episode


def score_file(
    root: DatasetRoot, dataset: str, split: str, preds_path: str | Path, allow_partial: bool = False
) -> tuple[dict, dict[str, dict]]:
    """Read a leaderboard file strictly and :func:`score` it (errors name the file)."""
    preds = viewpoints(read_leaderboard(preds_path))
    return score(root, dataset, split, preds, allow_partial=allow_partial, source=str(preds_path))
