"""R4R (Room-for-Room; Jain et al. 2019, "Stay on the Path", arXiv 1905.12255) built from R2R annotations.

The rules follow the reference generator ``google-research/google-research: r4r/r4r_generate_data.py``
(graph from ``r4r/graph_utils.py``), run as its README does (``--distance_threshold=3.0``, no heading
threshold). Written here from that description, not copied:

1. Graph: the included viewpoints, an edge wherever ``unobstructed`` is set, weighted by the 3-D
   Euclidean distance (``weight3d``), which is exactly :class:`ScanGraph`; distances are shortest-path
   metres on it.
2. Pairs: per scan, EVERY ordered pair ``(first, second)`` of the split's R2R path records, a path with
   itself included (the reference loops ``for first in values: for second in values`` with no check;
   its README counts confirm it: kept + filtered = sum over scans of n_scan^2, e.g. 25,930 + 381,581 =
   407,511 on train). Scans in order of first appearance in the R2R file, pairs first-major in file order.
3. Join test: a pair is kept when the shortest-path distance from the last viewpoint of ``first`` to the
   first viewpoint of ``second`` is ``<= threshold`` (the reference drops it when ``> threshold``).
   Unreachable pairs (infinite distance) are dropped.
4. No other filter: a joined path may revisit viewpoints and may end near (or at) its start. The
   reference's optional heading filter is off by convention (README: "Conventionally this check is
   disabled") and is not implemented here.
5. ``path = first.path[:-1] + shortest_path(first end, second start) + second.path[1:]`` (when the two
   coincide the connection is that single viewpoint).
6. ``distance = first.distance + connection distance + second.distance`` (the R2R ``distance`` fields
   as given, not recomputed, not rounded).
7. ``instructions``: every pairing ``a + b`` for ``a`` in first's and ``b`` in second's instructions,
   first-major (3 x 3 = 9 for most R2R paths), concatenated with no separator: R2R instructions mostly
   end in ``". "``, so the seam reads ``"... stop. Walk ..."``.
8. ``heading = first.heading``; ``scan``; ``path_id`` = :data:`PATH_ID_BASE` + the index of the record in
   the split's full output (100000, 100001, ...; the reference numbers them 0, 1, ..., which R2R's own
   path_ids reuse: R2R and R4R instr_ids ``{path_id}_{j}`` never meet here); extra fields ``shortest_path_distance`` and
   ``shortest_path`` (from the joined path's start to its goal), ``first_path_id``, ``second_path_id``.
   Keys are written in sorted order, like the reference's ``json.dump(sort_keys=True)``.

Reference counts (R4R README, R2R train / val_seen / val_unseen at 3.0 m): 25,930 / 115 / 5,018 paths,
233,613 / 1,035 / 45,162 instructions.

Addition of ours: ``max_paths`` keeps a uniform random subset (numpy ``default_rng(seed)``, without
replacement) of the joined paths, in generation order and with their full-run ``path_id``, so a
subsampled file is a subset of the full one. Without it the output has no randomness at all.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..errors import ConfigError, DataError
from .annotations import annotation_file
from .jsonio import read_json, write_json_atomic
from .root import DatasetRoot

R4R_SPLITS = ("train", "val_seen", "val_unseen")  # R2R splits with reference paths (test has only starts)
DISTANCE_THRESHOLD = 3.0  # metres, the reference README's (and R2R's success) threshold


@dataclass
class R4RStats:
    """What one split's generation produced (means over joined paths; steps = viewpoints in a path)."""

    split: str
    file: str
    r2r_paths: int
    pairs: int  # ordered pairs considered (sum over scans of n_scan^2)
    filtered_distance: int  # pairs dropped by the join test
    paths: int  # joined paths written (after max_paths)
    instructions: int
    mean_distance: float  # metres, the records' ``distance``
    mean_steps: float
    mean_shortest_path_distance: float
    mean_shortest_path_steps: float
    min_steps: int
    median_steps: float
    max_steps: int
    revisiting: int  # joined paths that visit some viewpoint twice
    self_joins: int  # paths joined with themselves

    def to_dict(self) -> dict:
        return asdict(self)


def _r2r_records(root: DatasetRoot, split: str) -> list[dict]:
    """The split's R2R path records, validated (graph steps via ``root.episodes``, plus ``distance``)."""
    file = root.annotation_file("R2R", split)
    episodes = root.episodes("R2R", split)  # raises DataError on malformed records or non-edge steps
    if not any(ep.has_goal for ep in episodes):
        raise DataError(file, None, f"R2R {split} has no reference paths (a test split): R4R cannot be built from it")
    records = read_json(file)
    for rec in records:
        d = rec.get("distance")
        if not isinstance(d, (int, float)) or isinstance(d, bool) or not math.isfinite(d):
            raise DataError(file, f"path_id {rec['path_id']}.distance", "missing or not a finite number")
    return records


PATH_ID_BASE = 100_000  # R4R's first path_id: above every R2R path_id (at most 7,323), so no instr_id is shared


def join_r2r(
    root: DatasetRoot, records: list[dict], threshold: float = DISTANCE_THRESHOLD, desc: str = "r4r"
) -> tuple[list[dict], int]:
    """Join R2R path records into R4R records (module docstring, rules 2-8).

    Returns:
        the joined records (``path_id`` = PATH_ID_BASE + 0, 1, ... in generation order) and the number of
        ordered pairs considered.
    """
    top = max((int(r["path_id"]) for r in records), default=-1)
    if top >= PATH_ID_BASE:
        raise DataError(f"R2R path_id {top}: not below {PATH_ID_BASE}, R4R's first path_id (they would collide)")
    by_scan: dict[str, list[dict]] = {}
    for rec in records:
        by_scan.setdefault(rec["scan"], []).append(rec)
    out: list[dict] = []
    pairs = 0
    for scan, recs in tqdm(by_scan.items(), desc=desc, unit="scan", leave=False):
        g = root.graph(scan)
        ends = np.array([g.idx(r["path"][-1]) for r in recs])  # [n]
        starts = np.array([g.idx(r["path"][0]) for r in recs])  # [n]
        gap = g.dist[np.ix_(ends, starts)]  # [n, n] metres from first's end to second's start
        pairs += gap.size
        for a, b in zip(*np.nonzero(gap <= threshold)):  # row-major: first-major, file order
            first, second = recs[a], recs[b]
            link = g.shortest_path(first["path"][-1], second["path"][0])
            path = first["path"][:-1] + link + second["path"][1:]
            rec = {
                "path": path,
                "distance": float(first["distance"]) + float(gap[a, b]) + float(second["distance"]),
                "instructions": [x + y for x in first["instructions"] for y in second["instructions"]],
                "heading": first["heading"],
                "path_id": PATH_ID_BASE + len(out),
                "scan": scan,
                "shortest_path_distance": g.distance(path[0], path[-1]),
                "shortest_path": g.shortest_path(path[0], path[-1]),
                "first_path_id": first["path_id"],
                "second_path_id": second["path_id"],
            }
            out.append(dict(sorted(rec.items())))
    return out, pairs


def subsample(records: list[dict], max_paths: int | None, seed: int) -> list[dict]:
    """At most ``max_paths`` records, drawn uniformly without replacement, kept in their order."""
    if max_paths is None or len(records) <= max_paths:
        return records
    keep = np.sort(np.random.default_rng(seed).choice(len(records), size=max_paths, replace=False))
    return [records[i] for i in keep]


def _stats(split: str, file: Path, n_r2r: int, pairs: int, joined: int, records: list[dict]) -> R4RStats:
    steps = np.array([len(r["path"]) for r in records]) if records else np.zeros(1, dtype=int)

    def mean(key, f=float):
        return float(np.mean([f(r[key]) for r in records])) if records else 0.0

    return R4RStats(
        split=split,
        file=str(file),
        r2r_paths=n_r2r,
        pairs=pairs,
        filtered_distance=pairs - joined,
        paths=len(records),
        instructions=sum(len(r["instructions"]) for r in records),
        mean_distance=mean("distance"),
        mean_steps=float(steps.mean()),
        mean_shortest_path_distance=mean("shortest_path_distance"),
        mean_shortest_path_steps=mean("shortest_path", len),
        min_steps=int(steps.min()),
        median_steps=float(np.median(steps)),
        max_steps=int(steps.max()),
        revisiting=sum(len(set(r["path"])) < len(r["path"]) for r in records),
        self_joins=sum(r["first_path_id"] == r["second_path_id"] for r in records),
    )


def make_r4r_split(
    root: DatasetRoot, split: str, threshold: float = DISTANCE_THRESHOLD, seed: int = 0, max_paths: int | None = None
) -> R4RStats:
    """Build ``R4R_{split}.json`` from the root's ``R2R_{split}.json`` into ``root.work/annotations``."""
    if not (math.isfinite(threshold) and threshold >= 0):
        raise ConfigError(f"--threshold must be a finite number >= 0 (metres), got {threshold}")
    if max_paths is not None and max_paths < 1:
        raise ConfigError(f"--max-per-split must be >= 1, got {max_paths}")
    records = _r2r_records(root, split)
    joined, pairs = join_r2r(root, records, threshold, desc=f"R4R {split}")
    kept = subsample(joined, max_paths, seed)
    out = annotation_file(root.work, "R4R", split)
    write_json_atomic(out, kept)
    return _stats(split, out, len(records), pairs, len(joined), kept)


def make_r4r(
    root: DatasetRoot,
    splits=R4R_SPLITS,
    threshold: float = DISTANCE_THRESHOLD,
    seed: int = 0,
    max_paths: int | None = None,
) -> list[R4RStats]:
    """:func:`make_r4r_split` for each split."""
    return [make_r4r_split(root, s, threshold=threshold, seed=seed, max_paths=max_paths) for s in splits]
