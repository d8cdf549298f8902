"""Reference navigation metrics on one scan graph: TL NE SR OSR SPL nDTW sDTW CLS.

Definitions follow the R2R evaluator (Matterport3DSimulator ``tasks/R2R/eval.py``) and DUET
(``map_nav_src/utils/eval_utils.py``: ``cal_dtw``, ``cal_cls``), with the 3.0 m success threshold:

- TL   = sum_i d(v_i, v_{i+1}) along the predicted viewpoints;   NE = d(v_N, goal)
- SR   = NE < 3.0;   OSR = min_i d(v_i, goal) < 3.0
- SPL  = SR * L / max(TL, L), L = d(start, goal) (R2R/R4R/SYN; the official scorer's shortest distance)
- nDTW = exp(-DTW(pred, ref) / (3.0 * |ref|)), DTW the classic dynamic-time-warping cost over
  d(pred_i, ref_j);   sDTW = SR * nDTW
- CLS  (Jain et al. 2019): PC = mean_r exp(-min_p d(r, p) / 3.0), EPL = PC * length(ref),
  LS = EPL / (EPL + |EPL - length(pred)|), CLS = PC * LS

REVERIE (DUET's rule): success means the final viewpoint is in the goal set (every viewpoint from which
the target object is visible); OSR means any trajectory viewpoint is in it; SPL uses L = length of the
annotated path; NE is measured to the annotated goal.

Every function takes a :class:`ScanGraph` and integer node indices (``graph.idx(vp)``) and is pure.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from ..data.connectivity import ScanGraph

SUCCESS_DISTANCE = 3.0  # metres: the R2R success threshold (also the nDTW/CLS scale)
METRICS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "sDTW", "CLS")
PERCENT_METRICS = ("SR", "OSR", "SPL", "nDTW", "sDTW", "CLS")  # reported in percent in summaries


def collapse_repeats(ix: Sequence[int]) -> np.ndarray:
    """[T] node indices -> [T'] with consecutive duplicates removed (turning in place is not a step)."""
    ix = np.asarray(ix, dtype=np.int64)
    if ix.size == 0:
        return ix
    keep = np.ones(ix.size, dtype=bool)
    keep[1:] = ix[1:] != ix[:-1]
    return ix[keep]


def path_length(graph: ScanGraph, ix: Sequence[int]) -> float:
    """Sum of shortest-path metres between consecutive nodes of [T] indices (0 for T <= 1)."""
    ix = np.asarray(ix, dtype=np.int64)
    return float(graph.dist[ix[:-1], ix[1:]].sum()) if ix.size > 1 else 0.0


def dtw(graph: ScanGraph, pred: Sequence[int], ref: Sequence[int]) -> float:
    """Classic DTW cost between [P] predicted and [R] reference nodes, cost d(pred_i, ref_j).

    D[i, j] = c[i, j] + min(D[i-1, j], D[i, j-1], D[i-1, j-1]); each row is computed at once with the
    min-plus prefix form D[i, j] = C[j] + min_{k <= j} (m[k] - C[k]), where m[k] = c[i, k] +
    min(D[i-1, k], D[i-1, k-1]) and C is the row's cumulative cost.
    """
    pred, ref = np.asarray(pred, dtype=np.int64), np.asarray(ref, dtype=np.int64)
    cost = graph.dist[np.ix_(pred, ref)]  # [P, R]
    prev = np.full(ref.size + 1, np.inf)  # D[i-1, 0..R]
    prev[0] = 0.0
    for row in cost:
        m = row + np.minimum(prev[1:], prev[:-1])  # [R]: arrive from above or diagonal
        csum = np.cumsum(row)
        cur = np.empty_like(prev)
        cur[0] = np.inf
        cur[1:] = csum + np.minimum.accumulate(m - csum)  # then any run of steps from the left
        prev = cur
    return float(prev[-1])


def ndtw(graph: ScanGraph, pred: Sequence[int], ref: Sequence[int], threshold: float = SUCCESS_DISTANCE) -> float:
    """Normalised DTW in [0, 1]: exp(-DTW / (threshold * |ref|)), on the given (already collapsed) nodes."""
    return float(np.exp(-dtw(graph, pred, ref) / (threshold * len(ref))))


def cls(graph: ScanGraph, pred: Sequence[int], ref: Sequence[int], threshold: float = SUCCESS_DISTANCE) -> float:
    """Coverage weighted by Length Score (Jain et al. 2019; DUET's ``cal_cls``) in [0, 1]."""
    pred, ref = np.asarray(pred, dtype=np.int64), np.asarray(ref, dtype=np.int64)
    coverage = float(np.exp(-graph.dist[np.ix_(ref, pred)].min(axis=1) / threshold).mean())
    expected = coverage * path_length(graph, ref)
    denom = expected + abs(expected - path_length(graph, pred))
    return coverage * (expected / denom if denom > 0 else 1.0)


def episode_metrics(
    graph: ScanGraph,
    pred: Sequence[int],
    ref: Sequence[int],
    goals: Iterable[int] | None = None,
    threshold: float = SUCCESS_DISTANCE,
) -> dict[str, float]:
    """All metrics of one episode, as fractions (TL, NE in metres).

    Args:
        pred: [T] predicted node indices starting at the start node; consecutive duplicates
            (stopping or turning in place in the leaderboard format) are collapsed before DTW and CLS;
            they change neither TL nor NE/SR/OSR.
        ref: [R] annotated path node indices (ref[0] = start, ref[-1] = goal).
        goals: REVERIE goal set (nodes from which the target object is visible), or None for the R2R
            rules. With it, SR/OSR test membership and SPL uses the annotated path length.
    Returns:
        {TL, NE, SR, OSR, SPL, nDTW, sDTW, CLS}.
    """
    pred = collapse_repeats(pred)
    ref = collapse_repeats(ref)
    goal = int(ref[-1])
    tl = path_length(graph, pred)
    to_goal = graph.dist[pred, goal]  # [T]
    ne = float(to_goal[-1])
    if goals is None:
        sr = float(ne < threshold)
        osr = float(to_goal.min() < threshold)
        best = float(graph.dist[ref[0], goal])
    else:
        goal_set = set(int(g) for g in goals)
        sr = float(int(pred[-1]) in goal_set)
        osr = float(any(int(p) in goal_set for p in pred))
        best = path_length(graph, ref)
    spl = sr * best / max(tl, best) if max(tl, best) > 0 else sr
    nd = ndtw(graph, pred, ref, threshold)
    return {
        "TL": tl,
        "NE": ne,
        "SR": sr,
        "OSR": osr,
        "SPL": spl,
        "nDTW": nd,
        "sDTW": sr * nd,
        "CLS": cls(graph, pred, ref, threshold),
    }


def summarize(per_episode: Iterable[dict[str, float]]) -> dict[str, float]:
    """Means over episodes: SR OSR SPL nDTW sDTW CLS in percent (0-100), TL NE in metres, + ``episodes``."""
    rows = list(per_episode)
    out: dict[str, float] = {}
    for k in METRICS:
        vals = np.array([r[k] for r in rows], dtype=np.float64)
        mean = float(vals.mean()) if vals.size else float("nan")
        out[k] = 100.0 * mean if k in PERCENT_METRICS else mean
    out["episodes"] = len(rows)
    return out
