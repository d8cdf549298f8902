"""Leaderboard (submission) files: ``[{"instr_id": str, "trajectory": [[vp, heading, elevation], ...]}]``.

This is the format of the R2R/REVERIE evaluation servers and of the reference evaluator. Headings and
elevations are radians (MatterSim convention); the scorer only uses the viewpoints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from ..data.connectivity import ScanGraph
from ..data.jsonio import read_json, write_json_atomic
from ..errors import DataError

Step = tuple[str, float, float]  # (viewpoint, heading, elevation)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def read_leaderboard(path: str | Path) -> dict[str, list[Step]]:
    """Read a leaderboard file strictly: ``{instr_id: [(vp, heading, elevation), ...]}`` in file order.

    Raises DataError naming the file and the instr_id on malformed JSON, a record without
    ``instr_id``/``trajectory``, a duplicate instr_id, or a step that is not ``[str, number, number]``.
    """
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, list):
        raise DataError(path, None, 'expected a list of {"instr_id", "trajectory"} records')
    out: dict[str, list[Step]] = {}
    for k, rec in enumerate(data):
        if not isinstance(rec, dict):
            raise DataError(path, f"[{k}]", "expected an object with instr_id and trajectory")
        if "instr_id" not in rec:
            raise DataError(path, f"[{k}].instr_id", "missing")
        iid = rec["instr_id"]
        if not isinstance(iid, str):
            raise DataError(path, f"[{k}].instr_id", f"expected a string, got {iid!r}")
        where = f"instr_id {iid}"
        if iid in out:
            raise DataError(path, where, "duplicate record")
        if "trajectory" not in rec:
            raise DataError(path, f"{where}.trajectory", "missing")
        traj = rec["trajectory"]
        if not isinstance(traj, list):
            raise DataError(path, f"{where}.trajectory", "expected a list of [viewpoint, heading, elevation]")
        steps: list[Step] = []
        for t, st in enumerate(traj):
            if not (
                isinstance(st, list)
                and len(st) == 3
                and isinstance(st[0], str)
                and _is_number(st[1])
                and _is_number(st[2])
            ):
                raise DataError(
                    path,
                    f"{where}.trajectory[{t}]",
                    f"expected [viewpoint, heading, elevation] (str, number, number), got {st!r}"[:300],
                )
            steps.append((st[0], float(st[1]), float(st[2])))
        out[iid] = steps
    return out


def write_leaderboard(path: str | Path, trajectories: Mapping[str, Sequence[Sequence]]) -> None:
    """Write ``{instr_id: [(vp, heading, elevation), ...]}`` as a leaderboard file (atomically)."""
    recs = [
        {"instr_id": str(iid), "trajectory": [[str(vp), float(h), float(e)] for vp, h, e in traj]}
        for iid, traj in trajectories.items()
    ]
    write_json_atomic(path, recs)


def viewpoints(trajectories: Mapping[str, Sequence[Sequence]]) -> dict[str, list[str]]:
    """``{instr_id: [vp, ...]}`` from leaderboard trajectories (what the scorer consumes)."""
    return {iid: [st[0] for st in traj] for iid, traj in trajectories.items()}


def headed_trajectory(graph: ScanGraph, vps: Sequence[str], start_heading: float) -> list[Step]:
    """Leaderboard steps for a viewpoint sequence: the start with its heading and elevation 0, then
    each viewpoint with the heading/elevation of the move that reached it (kept when staying in place)."""
    steps: list[Step] = [(vps[0], float(start_heading), 0.0)]
    for a, b in zip(vps[:-1], vps[1:]):
        steps.append((b, *graph.heading_elevation(a, b)) if a != b else (b, steps[-1][1], steps[-1][2]))
    return steps
