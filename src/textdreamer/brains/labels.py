"""Brain labels: one JSONL record per (instr_id, step) along each ground-truth path (``labels collect``),
and with ``off_path=K`` one per viewpoint within K hops of the path but off it.

File: ``root.labels_dir()/{brain}_{split}.jsonl``; record::

    {"key": "SYN:12_0:3", "dataset", "instr_id", "scan", "step", "viewpoint", "heading" (radians, the
     agent's heading at that step = the direction of its last move; step 0: the episode heading),
     "instruction", "target", "teacher", "candidates": [[viewpoint, direction], ...] (imagination)}

Targets:
- state: ``done: <completed sub-instructions, the last two, '... ' before them if more, or 'nothing
  yet'>; now: <current sub-instruction>; next landmark: <landmark of the current sub-instruction, else
  of the next one that has one, else 'none'>``. Sub-instructions come from SYN's ``sub_instructions``
  (teacher ``oracle``), from the rule-based splitter + DP aligner (``aligner``, for R2R), or the whole
  string from a chat model (``api``).
- imagination (teacher ``captions``): for each candidate neighbour of the viewpoint, in the order of
  :func:`directions.candidates`, ``<direction>: <condensed caption of the neighbour>`` joined by "; "
  (see :mod:`text`); capped at ``MAX_TARGET_WORDS`` words by dropping objects (then rooms stay).

Off the path (``off_path=K``): every viewpoint within K hops of the path and not on it gets the record of
the path step :func:`oracle_step` picks for it (the nearest, later on ties), key ``{dataset}:{instr_id}:
{step}@{viewpoint}``, at the heading of the last move of the shortest walk there from that step's
viewpoint. The state target is that step's (what the oracle serves off the path, and what the policy's
sampled rollouts ask the brain about); the imagination target describes the off-path viewpoint's own
candidates.

Resumable: records are appended and flushed one by one; on start the existing file is read, a truncated
last line is cut off (and redone), and keys already present are skipped.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..data.annotations import Episode, annotation_file
from ..data.root import DatasetRoot
from ..data.views import ViewText
from ..errors import ConfigError, DataError
from .aligner import Aligner, oracle_current
from .api_teacher import ApiStateTeacher, ChatClient
from .directions import candidates, move_heading, snap_heading
from .text import Condenser, LandmarkFinder, landmark_vocabulary

MAX_TARGET_WORDS = 48  # imagination targets longer than this drop object phrases (<= 64 tokens)
TEACHERS = {"state": ("oracle", "aligner", "api"), "imagination": ("captions",)}


@dataclass
class LabelItem:
    """One (episode, step) to label."""

    dataset: str
    split: str
    episode: Episode
    step: int
    viewpoint: str
    heading: float

    @property
    def off_path(self) -> bool:
        return self.viewpoint != self.episode.path[self.step]

    @property
    def key(self) -> str:
        key = f"{self.dataset}:{self.episode.instr_id}:{self.step}"
        return f"{key}@{self.viewpoint}" if self.off_path else key


def path_items(dataset: str, split: str, episodes: Iterable[Episode], root: DatasetRoot) -> Iterator[LabelItem]:
    """Every step of every ground-truth path (test episodes without a goal are skipped), scan by scan
    (so each scan's captions are read once)."""
    for ep in sorted(episodes, key=lambda e: e.scan):
        if not ep.has_goal:
            continue
        g = root.graph(ep.scan)
        for t, vp in enumerate(ep.path):
            yield LabelItem(dataset, split, ep, t, vp, move_heading(g, ep.path, t, ep.heading))


def oracle_step(hops: np.ndarray, path: list[int], vp: int) -> int:
    """The ground-truth step whose state label the agent at node ``vp`` gets.

    Args:
        hops: [N, N] shortest-path edge counts of the scan graph (``ScanGraph.hops``, inf: unreachable).
        path: node indices of the ground-truth path, step 0 first.
        vp: the agent's node.
    Returns the step whose viewpoint is fewest hops from ``vp``; ties go to the later step, so on the
    path it is the step of ``vp`` itself (its last one if the path passes ``vp`` twice).
    """
    d = hops[vp, path]
    return int(len(path) - 1 - np.argmin(d[::-1]))


def off_path_items(
    dataset: str, split: str, episodes: Iterable[Episode], root: DatasetRoot, hops: int
) -> Iterator[LabelItem]:
    """The viewpoints within ``hops`` hops of each ground-truth path and not on it (module docstring),
    scan by scan, each as the item of its :func:`oracle_step` step."""
    if hops <= 0:
        return
    for ep in sorted(episodes, key=lambda e: e.scan):
        if not ep.has_goal:
            continue
        g = root.graph(ep.scan)
        path = [g.idx(v) for v in ep.path]
        near = np.flatnonzero(g.hops[path].min(0) <= hops)
        for k in sorted(set(near.tolist()) - set(path)):
            t = oracle_step(g.hops, path, k)
            walk = g.shortest_path(ep.path[t], g.viewpoints[k])
            yield LabelItem(dataset, split, ep, t, walk[-1], move_heading(g, walk, len(walk) - 1, ep.heading))


# ---- state targets ----------------------------------------------------------------------------------
def _clause(text: str) -> str:
    """A sub-instruction as target text: whitespace collapsed, no end punctuation or leading and/then."""
    return re.sub(
        r"^((and|then|next|finally|after that|now),?\s+)+",
        "",
        " ".join(text.strip().rstrip(".,;!").split()),
        flags=re.I,
    )


def state_target(segments: list[str], current: int, landmarks: LandmarkFinder) -> str:
    """'done: ...; now: ...; next landmark: ...' for the agent executing ``segments[current]``."""
    done = [_clause(s) for s in segments[:current]]
    done_text = ("... " if len(done) > 2 else "") + ", ".join(done[-2:]) if done else "nothing yet"
    landmark = next((lm for s in segments[current:] if (lm := landmarks.find(s))), None) or "none"
    return f"done: {done_text}; now: {_clause(segments[current])}; next landmark: {landmark}"


class OracleTeacher:
    """State targets from SYN's per-step sub-instruction alignment."""

    name = "oracle"

    def __init__(self, root: DatasetRoot):
        self.root, self.landmarks = root, LandmarkFinder(landmark_vocabulary(root))

    def __call__(self, items: Iterable[LabelItem]) -> Iterator[tuple[LabelItem, str]]:
        for it in items:
            subs = it.episode.sub_instructions
            if not subs:
                raise DataError(
                    annotation_file(self.root.path, it.dataset, it.split),
                    f"path_id {it.episode.path_id}.sub_instructions",
                    "missing: the oracle teacher needs SYN alignments (use --teacher aligner)",
                )
            yield it, state_target([s["text"] for s in subs], oracle_current(subs, it.step), self.landmarks)


class AlignerTeacher:
    """State targets from the rule-based splitter and the DP landmark aligner (:mod:`aligner`)."""

    name = "aligner"

    def __init__(self, root: DatasetRoot, views: ViewText):
        self.aligner = Aligner(root, views)
        self._memo: dict[str, tuple[list[str], list[int]]] = {}

    def __call__(self, items: Iterable[LabelItem]) -> Iterator[tuple[LabelItem, str]]:
        for it in items:
            ep = it.episode
            if ep.instr_id not in self._memo:
                self._memo = {ep.instr_id: self.aligner.align(ep)}
            segs, steps = self._memo[ep.instr_id]
            yield it, state_target(segs, steps[it.step], self.aligner.landmarks)


# ---- imagination targets -------------------------------------------------------------------------------
class CaptionTeacher:
    """Imagination targets: the candidates' condensed captions by direction."""

    name = "captions"

    def __init__(self, root: DatasetRoot, views: ViewText):
        self.root, self.condenser = root, Condenser(views)

    def candidates(self, it: LabelItem) -> list[tuple[str, str]]:
        return candidates(self.root.graph(it.episode.scan), it.viewpoint, snap_heading(it.heading))

    def target(self, scan: str, cands: list[tuple[str, str]]) -> str:
        for k in (self.condenser.max_objects, 1, 0):
            text = "; ".join(f"{w}: {self.condenser.describe(scan, nb, k)}" for nb, w in cands)
            if len(text.split()) <= MAX_TARGET_WORDS:
                return text
        return " ".join(text.split()[:MAX_TARGET_WORDS])

    def __call__(self, items: Iterable[LabelItem]) -> Iterator[tuple[LabelItem, str]]:
        for it in items:
            yield it, self.target(it.episode.scan, self.candidates(it))


# ---- resumable JSONL ------------------------------------------------------------------------------------
class ResumableJSONL:
    """Append-only JSONL keyed by ``record["key"]``: reads what exists, drops a truncated last line."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.done: set[str] = set()
        self.dropped = 0
        if self.path.is_dir():
            raise DataError(self.path, None, "a directory, expected a labels file")
        if self.path.is_file():
            self._recover()
        self._f = open(self.path, "a", encoding="utf-8")

    def _recover(self) -> None:
        try:
            data = self.path.read_bytes()
        except OSError as e:
            raise DataError(self.path, None, f"unreadable ({type(e).__name__}: {e})") from None
        good = 0
        lines = data.splitlines(keepends=True)
        for n, line in enumerate(lines, 1):
            try:
                if not line.endswith(b"\n"):
                    raise ValueError("truncated")
                self.done.add(json.loads(line)["key"])
            except (ValueError, KeyError, TypeError):
                if n < len(lines):  # only the last line is cut off (an interrupted write); others are damage
                    raise DataError(self.path, f"line {n}", "malformed label record") from None
                break
            good += len(line)
        if good < len(data):
            self.dropped = data[good:].count(b"\n") + (0 if data.endswith(b"\n") else 1)
            with open(self.path, "r+b") as f:
                f.truncate(good)

    def append(self, record: dict) -> None:
        self._f.write(json.dumps(record, ensure_ascii=False) + "\n")
        self._f.flush()
        self.done.add(record["key"])

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_labels(path: str | Path, dataset: str | None = None) -> list[dict]:
    """Records of a labels file (of one dataset when given); DataError on a malformed line."""
    path = Path(path)
    if not path.is_file():
        what = "a directory, expected a labels file" if path.is_dir() else "labels file not found"
        raise DataError(path, None, f"{what} (run textdreamer labels collect)")
    out = []
    try:
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                rec = _label_record(line, path, n)
                if dataset is None or rec.get("dataset") == dataset:
                    out.append(rec)
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, None, f"unreadable ({type(e).__name__}: {e})") from None
    return out


def _label_record(line: str, path: Path, n: int) -> dict:
    """Line ``n`` of a labels file as a record; DataError when it is malformed (a missing key, text that
    is not a string, a heading that is not a finite number)."""
    try:
        rec = json.loads(line)
        for k in ("key", "instr_id", "scan", "viewpoint", "heading", "instruction", "target"):
            rec[k]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise DataError(path, f"line {n}", "malformed label record") from None
    if not all(isinstance(rec[k], str) for k in ("key", "instr_id", "scan", "viewpoint", "instruction", "target")):
        raise DataError(path, f"line {n}", "malformed label record (key, ids and texts must be strings)")
    h = rec["heading"]
    if isinstance(h, bool) or not isinstance(h, (int, float)) or not math.isfinite(h):
        raise DataError(path, f"line {n}.heading", f"expected a finite number (radians), got {h!r}"[:200])
    return rec


def episode_labels(root: DatasetRoot, dataset: str, brain: str, instr_id: str) -> dict[int, str]:
    """{step: target} of one episode's ground-truth path (off-path records left out), from the brain's
    labels files of the dataset's splits (empty where none were collected); only lines naming the
    episode's key are parsed."""
    prefix = f"{dataset}:{instr_id}:"
    out: dict[int, str] = {}
    for split in root.datasets().get(dataset, []):
        path = labels_path(root, brain, split)
        if not path.is_file():
            continue
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if f'"{prefix}' in line and (rec := _label_record(line, path, n))["key"].startswith(prefix):
                    step = rec["key"][len(prefix) :]
                    if "@" not in step:  # off-path records are not the path's
                        out[int(step)] = rec["target"]
    return out


def labels_path(root: DatasetRoot, brain: str, split: str) -> Path:
    return root.labels_dir() / f"{brain}_{split}.jsonl"


def make_teacher(
    root: DatasetRoot, dataset: str, brain: str, teacher: str | None, views: ViewText, api_options: dict | None = None
):
    """The teacher callable of a brain; the default is oracle (SYN) or aligner (others) for state."""
    if brain not in TEACHERS:
        raise ConfigError(f"unknown brain {brain!r} (choose from {', '.join(TEACHERS)})")
    teacher = teacher or ("captions" if brain == "imagination" else "oracle" if dataset == "SYN" else "aligner")
    if teacher not in TEACHERS[brain]:
        raise ConfigError(
            f"teacher {teacher!r} does not make {brain} labels (choose from {', '.join(TEACHERS[brain])})"
        )
    if teacher == "captions":
        return CaptionTeacher(root, views)
    if teacher == "oracle":
        return OracleTeacher(root)
    if teacher == "aligner":
        return AlignerTeacher(root, views)
    opts = dict(api_options or {})
    workers = opts.pop("workers", 4)
    return ApiStateTeacher(ChatClient(**opts), Condenser(views), root, workers=workers)


def collect_labels(
    root: DatasetRoot,
    dataset: str,
    brain: str,
    splits: Iterable[str],
    teacher: str | None = None,
    api_options: dict | None = None,
    limit: int | None = None,
    on_record: Callable[[dict], None] | None = None,
    off_path: int = 0,
) -> dict[str, dict]:
    """Write (or complete) the labels files of the splits; returns per split {written, skipped, path}.
    ``off_path``: also the viewpoints within that many hops of each path (module docstring)."""
    if off_path < 0:
        raise ConfigError(f"off_path (labels collect --off-path) must be >= 0, got {off_path}")
    if off_path and teacher == "api":  # refused before the chat client is built (the default is never api)
        raise ConfigError(
            "off-path state labels are the nearest path step's: collect them with --teacher oracle or aligner"
        )
    views = ViewText(root)
    teach = make_teacher(root, dataset, brain, teacher, views, api_options)
    summary = {}
    for split in splits:
        eps = root.episodes(dataset, split)
        path = labels_path(root, brain, split)
        with ResumableJSONL(path) as out:
            every = [*path_items(dataset, split, eps, root), *off_path_items(dataset, split, eps, root, off_path)]
            items = [it for it in every if it.key not in out.done]
            if limit is not None:
                items = items[:limit]
            skipped = len(every) - len(items)
            written = 0
            for it, target in tqdm(
                teach(items),
                total=len(items),
                desc=f"labels {brain} {split}",
                unit="rec",
                dynamic_ncols=True,
                disable=not items,
            ):
                rec = {
                    "key": it.key,
                    "dataset": dataset,
                    "instr_id": it.episode.instr_id,
                    "scan": it.episode.scan,
                    "step": it.step,
                    "viewpoint": it.viewpoint,
                    "heading": round(it.heading, 6),
                    "instruction": it.episode.instruction,
                    "target": target,
                    "teacher": teach.name,
                }
                if brain == "imagination":
                    rec["candidates"] = [list(c) for c in teach.candidates(it)]
                out.append(rec)
                written += 1
                if on_record is not None:
                    on_record(rec)
            summary[split] = {"written": written, "skipped": skipped, "dropped_partial": out.dropped, "path": str(path)}
    return summary


def default_splits(root: DatasetRoot, dataset: str) -> list[str]:
    """The dataset's splits that have paths (test has only start viewpoints and is skipped)."""
    return [s for s in root.datasets().get(dataset, []) if s != "test"]
