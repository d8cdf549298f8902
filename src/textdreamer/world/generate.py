"""Write a complete SYN dataset root (the real formats), deterministically for a seed.

Layout of the root::

    connectivity/scans.txt, {scan}_connectivity.json      Matterport3D graphs (layout.py)
    objects/REVERIE_BBoxes.json                            per-view object boxes (objects.py)
    captions/langnav/r2r_blip_DETR_vis2text/{scan}.json.gz per-view captions (captioner.py)
    annotations/SYN_{train,val_seen,val_unseen,test}.json  R2R format + sub_instructions (speaker.py)
    rooms.json                                             per scan: rooms, their objects, viewpoints
    landmarks.json                                         per instr_id: objects its sub-instructions name

Splits as R2R: ``train`` and ``val_seen`` paths (disjoint start/goal pairs) in the train houses,
``val_unseen`` and ``test`` in houses of their own. Unlike R2R, SYN test keeps its full paths.
Everything is written into a temporary folder next to the output and renamed at the end; every
random draw comes from a generator seeded by ``(seed, house index, stream)``, JSON is written with
sorted keys and rounded floats, gzip with ``mtime=0``: the same seed gives the same bytes.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import shutil
import string
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..data.connectivity import ScanGraph, load_scan_graph
from ..errors import ConfigError
from .captioner import Captioner
from .config import WorldConfig
from .layout import House, connectivity_entries, generate_layout
from .objects import place_objects, reverie_entry, view_detections
from .speaker import Speaker

SPLITS = ("train", "val_seen", "val_unseen", "test")
DATASET = "SYN"
CAPTION_DIR = Path("captions") / "langnav" / "r2r_blip_DETR_vis2text"
# Independent random streams per house.
LAYOUT, OBJECTS, POSES, CAPTIONS, PATHS, SPEAKER = range(6)
_ALNUM = string.ascii_letters + string.digits


def dump_json(path: Path, obj) -> None:
    """JSON with sorted keys (bytes depend only on the content)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, sort_keys=True), encoding="utf-8")


def dump_json_gz(path: Path, obj) -> None:
    """Gzip JSON with no name and mtime 0 in the header (reproducible bytes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
        gz.write(json.dumps(obj, sort_keys=True).encode("utf-8"))


def house_rng(seed: int, house: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([seed, house, stream])


def scan_id(seed: int, house: int) -> str:
    """11 characters like MP3D scan ids: ``syn{index:03d}`` + 5 characters drawn from the seed."""
    rng = np.random.default_rng([seed, house, 99])
    return f"syn{house:03d}" + "".join(_ALNUM[int(i)] for i in rng.integers(0, len(_ALNUM), 5))


def split_of_house(cfg: WorldConfig, h: int) -> str:
    if h < cfg.train_houses:
        return "train"
    return "val_unseen" if h < cfg.train_houses + cfg.val_unseen_houses else "test"


class HouseData:
    """One generated house with its graph, per-view detections and speaker."""

    def __init__(self, house: House, graph: ScanGraph, cfg: WorldConfig, seed: int, index: int):
        self.house, self.graph, self.cfg, self.index = house, graph, cfg, index
        self.vp_index = {v.id: i for i, v in enumerate(house.viewpoints)}
        self.included = [i for i, v in enumerate(house.viewpoints) if v.included]
        self.views = {i: view_detections(house, i, cfg) for i in self.included}
        self.visible = {i: {d.obj.id for dets in self.views[i] for d in dets} for i in self.included}
        self.speaker = Speaker(house, self.visible, cfg)
        self.seed = seed

    def bboxes(self) -> dict:
        return {f"{self.house.scan}_{self.house.viewpoints[i].id}": reverie_entry(self.views[i]) for i in self.included}

    def captions(self) -> dict:
        cap = Captioner(self.house, self.cfg, house_rng(self.seed, self.index, CAPTIONS))
        return {self.house.viewpoints[i].id: cap.view_captions(i, self.views[i]) for i in self.included}

    def candidate_paths(self) -> list[list[int]]:
        """All shortest paths (house viewpoint indices) that make episodes: ``min_hops..max_hops`` edges,
        at least ``min_path_m``, through 2+ rooms, ending where a landmark is visible."""
        g, cfg = self.graph, self.cfg
        out = []
        n = g.num_nodes
        for a in range(n):
            for b in range(n):
                if a == b or not (cfg.min_hops <= g.hops[a, b] <= cfg.max_hops + 1) or g.dist[a, b] < cfg.min_path_m:
                    continue
                path = [self.vp_index[v] for v in g.shortest_path(g.viewpoints[a], g.viewpoints[b])]
                if not cfg.min_hops <= len(path) - 1 <= cfg.max_hops:
                    continue
                if len({self.house.viewpoints[i].room for i in path}) < 2:
                    continue
                if self.speaker.goal_landmark(path) is None:
                    continue
                out.append(path)
        return out

    def episodes(self, split_counts: dict[str, int], first_path_id: dict[str, int]) -> tuple[dict, dict]:
        """Path records per split and landmark metadata per instr_id, from this house's path stream."""
        rng = house_rng(self.seed, self.index, PATHS)
        srng = house_rng(self.seed, self.index, SPEAKER)
        cands = self.candidate_paths()
        order = rng.permutation(len(cands))
        records: dict[str, list] = {s: [] for s in split_counts}
        meta: dict[str, dict] = {}
        pos = 0
        for split, count in split_counts.items():
            for k in range(min(count, len(order) - pos)):
                path = cands[int(order[pos])]
                pos += 1
                heading = round(float(rng.uniform(0, 2 * math.pi)), 3)
                pid = first_path_id[split] + k
                instrs = [self.speaker.describe(path, heading, srng) for _ in range(self.cfg.instructions_per_path)]
                vps = [self.house.viewpoints[i].id for i in path]
                records[split].append(
                    {
                        "distance": round(self.graph.path_length(vps), 2),
                        "scan": self.house.scan,
                        "path_id": pid,
                        "path": vps,
                        "heading": heading,
                        "instructions": [d["text"] for d in instrs],
                        "sub_instructions": [d["sub_instructions"] for d in instrs],
                    }
                )
                for j, d in enumerate(instrs):
                    meta[f"{pid}_{j}"] = {"split": split, "goal_obj": d["goal_obj"], "landmarks": d["landmarks"]}
        return records, meta

    def rooms_record(self) -> dict:
        h, c = self.house, self.cfg
        r3 = lambda xs: [round(float(x), 3) for x in xs]  # noqa: E731
        rooms = {}
        for r in h.rooms:
            rooms[r.id] = {
                "type": r.type,
                "floor": r.floor,
                "parent": r.parent,
                "bounds": r3(r.bounds_m(c.cell_m)),
                "viewpoints": [h.viewpoints[i].id for i in r.vps],
                "doors": sorted(h.adjacent_rooms(r.id)),
                "objects": {
                    o.id: {
                        "name": o.name,
                        "category": o.kind.category,
                        "attribute": o.attribute,
                        "label": o.label,
                        "position": r3(o.pos),
                    }
                    for o in r.objects
                },
            }
        vps = {
            v.id: {
                "room": v.room,
                "type": h.room(v.room).type if v.room else "outside",
                "floor": v.floor,
                "included": v.included,
            }
            for v in h.viewpoints
        }
        doors = [
            {
                "rooms": list(d.rooms),
                "kind": d.kind,
                "edges": [[h.viewpoints[a].id, h.viewpoints[b].id] for a, b in d.edges],
            }
            for d in h.doors
        ]
        return {"floors": h.floors, "rooms": rooms, "viewpoints": vps, "doors": doors}


def build_house(cfg: WorldConfig, seed: int, index: int, conn_dir: Path) -> HouseData:
    """Generate house ``index``: layout, objects, connectivity file (written to ``conn_dir``), graph."""
    scan = scan_id(seed, index)
    house = generate_layout(scan, cfg, house_rng(seed, index, LAYOUT))
    place_objects(house, cfg, house_rng(seed, index, OBJECTS))
    f = conn_dir / f"{scan}_connectivity.json"
    dump_json(f, connectivity_entries(house, cfg, house_rng(seed, index, POSES)))
    return HouseData(house, load_scan_graph(f, scan), cfg, seed, index)


def generate_world(out: str | Path, cfg: WorldConfig, overwrite: bool = False, progress: bool = True) -> Path:
    """Generate the SYN root at ``out`` (atomically: temporary folder, then rename). Returns the path."""
    cfg.validate()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"--out {out}: folder exists and is not empty (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        _write_root(tmp, cfg, progress)
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out


def _write_root(root: Path, cfg: WorldConfig, progress: bool) -> None:
    seed = cfg.seed
    n_houses = cfg.train_houses + cfg.val_unseen_houses + cfg.test_houses
    conn = root / "connectivity"
    conn.mkdir(parents=True)
    per_split = {
        "train": cfg.train_paths_per_house,
        "val_seen": cfg.val_seen_paths_per_house,
        "val_unseen": cfg.val_unseen_paths_per_house,
        "test": cfg.test_paths_per_house,
    }
    next_id = 1  # path ids: unique over the dataset, in house order
    records: dict[str, list] = {s: [] for s in SPLITS}
    landmarks, rooms, bboxes, scans = {}, {}, {}, []
    for h in tqdm(range(n_houses), desc="world houses", unit="house", disable=not progress, leave=False):
        hd = build_house(cfg, seed, h, conn)
        scans.append(hd.house.scan)
        split = split_of_house(cfg, h)
        counts = (
            {"train": per_split["train"], "val_seen": per_split["val_seen"]}
            if split == "train"
            else {split: per_split[split]}
        )
        first = {}
        for s, c in counts.items():
            first[s], next_id = next_id, next_id + c
        recs, meta = hd.episodes(counts, first)
        for s, r in recs.items():
            records[s].extend(r)
        landmarks.update(meta)
        rooms[hd.house.scan] = hd.rooms_record()
        bboxes.update(hd.bboxes())
        dump_json_gz(root / CAPTION_DIR / f"{hd.house.scan}.json.gz", hd.captions())
    (conn / "scans.txt").write_text("".join(s + "\n" for s in scans))
    for s in SPLITS:
        dump_json(root / "annotations" / f"{DATASET}_{s}.json", records[s])
    dump_json(root / "objects" / "REVERIE_BBoxes.json", bboxes)
    dump_json(root / "rooms.json", rooms)
    dump_json(root / "landmarks.json", landmarks)
