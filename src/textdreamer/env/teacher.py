"""Teachers for imitation: the ground-truth next hop (behaviour cloning) and DUET's
pseudo-interactive demonstrator (PID) over the agent's partial graph.

PID (DUET, ``_teacher_action``; ATD Sec. 3.3): at the goal the target is STOP; otherwise it is the
unvisited node j of the agent's partial graph minimising ``d(cur, j) + d(j, goal)`` with d the
shortest-path metres on the full scan graph. All functions here are pure.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from ..data.annotations import Episode
from ..data.connectivity import ScanGraph

TIE_TOL = 1e-6  # metres: costs this close count as tied (nodes along one shortest path tie up to rounding)


def _path_position(path: Sequence[str], current: str, visited: Sequence[str] | None) -> int | None:
    """Index of ``current`` on ``path`` (None when off the path).

    Without ``visited`` the last occurrence is used (so a looping annotation cannot trap the agent);
    with ``visited`` (the agent's viewpoints so far) the first occurrence at or after its progress,
    i.e. the number of path nodes matched in order as a subsequence of ``visited``, minus one.
    """
    occ = [i for i, v in enumerate(path) if v == current]
    if not occ:
        return None
    if visited is None or len(occ) == 1:
        return occ[-1]
    k = 0
    for v in visited:
        if k < len(path) and v == path[k]:
            k += 1
    return next((i for i in occ if i >= k - 1), occ[-1])


def gt_next_hop(
    graph: ScanGraph, episode: Episode, current_vp: str, visited: Sequence[str] | None = None
) -> str | None:
    """The ground-truth next viewpoint from ``current_vp``, or None (STOP) at the goal.

    On the annotated path: the next path node (stays in the annotation are skipped); off it: the
    first hop of the shortest path towards the goal. ``visited`` disambiguates paths that pass a
    viewpoint twice (see :func:`_path_position`).
    """
    if not episode.has_goal:
        raise ValueError(f"instr_id {episode.instr_id}: episode has no goal (test split): no teacher")
    goal = episode.goal
    if current_vp == goal:
        return None
    path = episode.path
    pos = _path_position(path, current_vp, visited)
    if pos is not None:
        while pos + 1 < len(path) and path[pos + 1] == current_vp:
            pos += 1
        if pos + 1 < len(path):
            return path[pos + 1]
    return graph.shortest_path(current_vp, goal)[1]


def pid_target_index(dist_row_cur, dist_col_goal, candidate_idx) -> int:
    """Position k in ``candidate_idx`` of the PID target, -1 when there is no candidate.

    Args:
        dist_row_cur: [N] metres from the current node to every node (``graph.dist[cur]``).
        dist_col_goal: [N] metres from every node to the goal (``graph.dist[:, goal]``).
        candidate_idx: [K] node indices of the unvisited candidates.
    Ties (within ``TIE_TOL``) go to the first candidate in ``candidate_idx`` order. STOP (current == goal) is the
    caller's check (:func:`pid_target` does it).
    """
    idx = np.asarray(candidate_idx, dtype=np.int64)
    if idx.size == 0:
        return -1
    cost = np.asarray(dist_row_cur, dtype=np.float64)[idx] + np.asarray(dist_col_goal, dtype=np.float64)[idx]
    return int(np.argmax(cost <= cost.min() + TIE_TOL))


def pid_target_masked(dist_cur, dist_goal, mask) -> np.ndarray:
    """Batched PID over node slots: [B] index of the slot minimising ``dist_cur + dist_goal`` among
    ``mask``-ed slots, -1 for rows without any.

    Args:
        dist_cur: [B, N] metres from each item's current node to the node in each slot.
        dist_goal: [B, N] metres from the node in each slot to the item's goal.
        mask: [B, N] bool, True for unvisited candidate slots.
    Ties (within ``TIE_TOL``) go to the lowest slot. (Torch tensors: pass ``.cpu().numpy()``.)
    """
    cost = np.where(np.asarray(mask, dtype=bool), np.asarray(dist_cur, float) + np.asarray(dist_goal, float), np.inf)
    best = cost.min(axis=-1, keepdims=True)
    out = np.argmax(cost <= best + TIE_TOL, axis=-1)
    return np.where(np.isfinite(best[..., 0]), out, -1)


def pid_target(graph: ScanGraph, current_vp: str, candidate_nodes: Iterable[str], goal: str) -> str | None:
    """DUET's pseudo-interactive demonstrator: None (STOP) when ``current_vp == goal``; else the
    unvisited node j minimising ``d(current, j) + d(j, goal)`` on the full graph, ties (within
    ``TIE_TOL`` metres, e.g. nodes along one shortest path) broken by the smallest viewpoint id.

    Raises ValueError when there is no candidate (DUET ignores such items in the loss) or no
    candidate can reach the goal.
    """
    if current_vp == goal:
        return None
    cands = sorted(set(candidate_nodes))
    if not cands:
        raise ValueError(f"{graph.scan}: no unvisited candidate at {current_vp}: PID has no target")
    g = graph.idx(goal)
    idx = [graph.idx(v) for v in cands]
    k = pid_target_index(graph.dist[graph.idx(current_vp)], graph.dist[:, g], idx)
    if not np.isfinite(graph.dist[idx[k], g]):
        raise ValueError(f"{graph.scan}: no candidate at {current_vp} reaches the goal {goal}")
    return cands[k]
