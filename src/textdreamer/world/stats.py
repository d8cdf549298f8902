"""Statistics of a SYN root: house graphs, episodes, instructions, and how ambiguous they are.

Ambiguity measures (per split):

- ``goal_landmark_visible_from_start``: fraction of instructions whose goal landmark (the object the
  stop phrase names) is visible in some view of the start viewpoint (REVERIE boxes).
- ``goal_room_visible_from_start``: fraction of episodes where any object of the goal's room is.
- ``door_steps_with_lookalike``: among path steps that cross a door, the fraction where the room
  being left has a door to another room of the same type as the one entered (two doors to bedrooms,
  say: "go into the bedroom" alone does not tell which).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..data.jsonio import read_json
from ..data.root import DatasetRoot
from ..errors import DataError
from .generate import DATASET, SPLITS


def _mean(xs) -> float:
    return round(float(np.mean(xs)), 3) if len(xs) else 0.0


def graph_stats(root: DatasetRoot, scans: list[str]) -> dict:
    nodes, degree, edges, excluded = [], [], [], []
    for s in scans:
        g = root.graph(s)
        nodes.append(g.num_nodes)
        excluded.append(len(g.excluded))
        degree.extend(len(n) for n in g.neighbors)
        edges.extend(
            float(np.linalg.norm(g.positions[i] - g.positions[j]))
            for i, ns in enumerate(g.neighbors)
            for j in ns
            if i < j
        )
    return {
        "houses": len(scans),
        "nodes_mean": _mean(nodes),
        "nodes_min": int(min(nodes, default=0)),
        "nodes_max": int(max(nodes, default=0)),
        "degree_mean": _mean(degree),
        "edge_m_mean": _mean(edges),
        "excluded_viewpoints": int(sum(excluded)),
    }


def world_stats(path: str | Path) -> dict:
    """All statistics of a SYN root as a JSON-able dict."""
    root = DatasetRoot(path)
    rooms_file = root.path / "rooms.json"
    rooms = read_json(rooms_file)
    marks = read_json(root.path / "landmarks.json")
    bboxes = root.bboxes
    out: dict = {"all": graph_stats(root, root.scans)}
    floors = [rooms[s]["floors"] for s in root.scans if s in rooms]
    out["all"]["two_floor_houses"] = int(sum(f == 2 for f in floors))
    out["all"]["rooms_per_house_mean"] = _mean([len(rooms[s]["rooms"]) for s in root.scans if s in rooms])
    out["all"]["objects_per_viewpoint_mean"] = _mean([len(v) for v in bboxes.values()])
    for split in SPLITS:
        eps = root.episodes(DATASET, split)
        scans = sorted({e.scan for e in eps})
        s_out = {"paths": len({e.path_id for e in eps}), "instructions": len(eps), **graph_stats(root, scans)}
        hops, metres, words, subs, lm_vis, room_vis, door_steps, lookalike = [], [], [], [], [], [], 0, 0
        seen_paths = set()
        for e in eps:
            if e.scan not in rooms:
                raise DataError(rooms_file, e.scan, "scan missing")
            vps = rooms[e.scan]["viewpoints"]
            objs_of = {rid: set(r["objects"]) for rid, r in rooms[e.scan]["rooms"].items()}
            start_seen = set(bboxes.get(f"{e.scan}_{e.start}", {}))
            words.append(len(e.instruction.split()))
            subs.append(len(e.sub_instructions or []))
            goal_obj = marks.get(e.instr_id, {}).get("goal_obj")
            lm_vis.append(goal_obj is not None and goal_obj in start_seen)
            if e.path_id in seen_paths:
                continue
            seen_paths.add(e.path_id)
            g = root.graph(e.scan)
            hops.append(len(e.path) - 1)
            metres.append(g.path_length(e.path))
            room_vis.append(bool(objs_of[vps[e.goal]["room"]] & start_seen))
            for a, b in zip(e.path[:-1], e.path[1:]):
                ra, rb = vps[a]["room"], vps[b]["room"]
                if ra == rb:
                    continue
                door_steps += 1
                others = set(rooms[e.scan]["rooms"][ra]["doors"]) - {rb}
                lookalike += any(rooms[e.scan]["rooms"][r]["type"] == vps[b]["type"] for r in others)
        s_out.update(
            {
                "hops_mean": _mean(hops),
                "path_m_mean": _mean(metres),
                "words_mean": _mean(words),
                "words_p10": float(np.percentile(words, 10)) if words else 0.0,
                "words_p90": float(np.percentile(words, 90)) if words else 0.0,
                "sub_instructions_mean": _mean(subs),
                "goal_landmark_visible_from_start": _mean(lm_vis),
                "goal_room_visible_from_start": _mean(room_vis),
                "door_steps_with_lookalike": round(lookalike / door_steps, 3) if door_steps else 0.0,
            }
        )
        out[split] = s_out
    return out


def print_stats(path: str | Path) -> None:
    print(json.dumps(world_stats(path), indent=2, sort_keys=True))
