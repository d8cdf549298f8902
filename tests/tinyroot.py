"""Hand-made tiny dataset roots for unit tests: two small scans in the real file formats."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np

from textdreamer.data.features import root_keys, write_features

# scanA: a 3x2 grid (2 m spacing) plus one excluded viewpoint; scanB: a line of 4 with a stair step.
SCANS = {
    "scanA": {
        "a0": (0.0, 0.0, 1.5),
        "a1": (2.0, 0.0, 1.5),
        "a2": (4.0, 0.0, 1.5),
        "a3": (0.0, 2.0, 1.5),
        "a4": (2.0, 2.0, 1.5),
        "a5": (4.0, 2.0, 1.5),
        "aX": (9.0, 9.0, 1.5),  # not included
    },
    "scanB": {"b0": (0.0, 0.0, 1.5), "b1": (0.0, 2.0, 1.5), "b2": (0.0, 4.0, 2.5), "b3": (0.0, 6.0, 3.5)},
}
EDGES = {
    "scanA": [("a0", "a1"), ("a1", "a2"), ("a3", "a4"), ("a4", "a5"), ("a0", "a3"), ("a1", "a4"), ("a2", "a5")],
    "scanB": [("b0", "b1"), ("b1", "b2"), ("b2", "b3")],
}
EXCLUDED = {"aX"}

ROOM = {
    "a0": "kitchen",
    "a1": "kitchen",
    "a2": "hallway",
    "a3": "bedroom",
    "a4": "bedroom",
    "a5": "bathroom",
    "b0": "living room",
    "b1": "living room",
    "b2": "stairs",
    "b3": "office",
}
OBJECTS = {
    "kitchen": ["white fridge", "wooden table"],
    "hallway": ["red rug"],
    "bedroom": ["blue bed", "lamp"],
    "bathroom": ["white toilet"],
    "living room": ["red sofa"],
    "stairs": ["railing"],
    "office": ["black desk"],
}

R2R = {
    "train": [
        {
            "path_id": 1,
            "scan": "scanA",
            "path": ["a0", "a1", "a2", "a5"],
            "heading": 1.57,
            "instructions": [
                "Walk through the kitchen past the table, go down the hallway and stop in the bathroom.",
                "Go straight out of the kitchen and turn left into the bathroom.",
            ],
        },
        {
            "path_id": 2,
            "scan": "scanB",
            "path": ["b0", "b1", "b2", "b3"],
            "heading": 0.0,
            "instructions": ["Walk past the red sofa and go up the stairs into the office."],
        },
    ],
    "val_seen": [
        {
            "path_id": 3,
            "scan": "scanA",
            "path": ["a3", "a4", "a5"],
            "heading": 1.57,
            "instructions": ["Leave the bedroom and stop at the toilet."],
        }
    ],
    "val_unseen": [
        {
            "path_id": 4,
            "scan": "scanA",
            "path": ["a0", "a3", "a4", "a5"],
            "heading": 0.0,
            "instructions": ["Go into the bedroom, turn right and stop in the bathroom.", "Walk to the bathroom."],
        },
        {
            "path_id": 5,
            "scan": "scanB",
            "path": ["b3", "b2", "b1"],
            "heading": 3.14,
            "instructions": ["Go down the stairs and stop by the sofa."],
        },
    ],
    "test": [{"path_id": 6, "scan": "scanB", "path": ["b0"], "heading": 0.0, "instructions": ["Go up the stairs."]}],
}


def _pose(x, y, z):
    return [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]


def _heading(src, dst):
    return math.atan2(dst[0] - src[0], dst[1] - src[1]) % (2 * math.pi)


def make_tiny_root(root: str | Path) -> Path:
    """Write the tiny root (connectivity, R2R + REVERIE annotations, bboxes, captions) and return it."""
    root = Path(root)
    (root / "connectivity").mkdir(parents=True, exist_ok=True)
    (root / "annotations").mkdir(exist_ok=True)
    (root / "objects").mkdir(exist_ok=True)
    capdir = root / "captions" / "langnav" / "r2r_blip_DETR_vis2text"
    capdir.mkdir(parents=True, exist_ok=True)
    (root / "connectivity" / "scans.txt").write_text("\n".join(SCANS) + "\n")
    bboxes, obj_id = {}, 0
    for scan, vps in SCANS.items():
        ids = list(vps)
        conn = []
        for vp in ids:
            linked = {b for a, b in EDGES[scan] if a == vp} | {a for a, b in EDGES[scan] if b == vp}
            conn.append(
                {
                    "image_id": vp,
                    "pose": _pose(*vps[vp]),
                    "height": 1.5,
                    "included": vp not in EXCLUDED,
                    "visible": [o in linked for o in ids],
                    "unobstructed": [o in linked for o in ids],
                }
            )
        (root / "connectivity" / f"{scan}_connectivity.json").write_text(json.dumps(conn))
        caps = {}
        for vp in ids:
            if vp in EXCLUDED:
                continue
            room = ROOM[vp]
            views, objs = {}, {}
            for ix in range(36):
                obj = OBJECTS[room][ix % len(OBJECTS[room])]
                dense = (
                    [
                        {
                            "obj_class": obj.split()[-1],
                            "coordinates": "10 20 200 300",
                            "confidence": "0.87",
                            "caption": f"a {obj}",
                        }
                    ]
                    if ix % 3 == 0
                    else []
                )
                views[str(ix)] = {"global_cap": f"a {room} with a {obj}", "dense_cap": dense}
            caps[vp] = views
            for name in OBJECTS[room]:
                obj_id += 1
                vis = [ix for ix in range(36) if ix % 4 == obj_id % 4]
                objs[str(obj_id)] = {
                    "name": name.split()[-1] if room != "kitchen" else f"kitchen#{name.split()[-1]}",
                    "visible_pos": vis,
                    "bbox2d": [[10, 10, 100 + ix, 80] for ix in vis],
                }
            bboxes[f"{scan}_{vp}"] = objs
        with gzip.open(capdir / f"{scan}.json.gz", "wt") as f:
            json.dump(caps, f)
    (root / "objects" / "REVERIE_BBoxes.json").write_text(json.dumps(bboxes, sort_keys=True))
    for split, items in R2R.items():
        recs = []
        for it in items:
            pos = SCANS[it["scan"]]
            dist = sum(math.dist(pos[a], pos[b]) for a, b in zip(it["path"][:-1], it["path"][1:]))
            recs.append({"distance": round(dist, 2), **it})
        (root / "annotations" / f"R2R_{split}.json").write_text(json.dumps(recs))
    # REVERIE: target object = first object visible at the last viewpoint of the path.
    goal_obj = next(iter(bboxes["scanA_a5"]))
    rev = [
        {
            "id": f"4_{goal_obj}",
            "path_id": 4,
            "objId": int(goal_obj),
            "scan": "scanA",
            "path": ["a0", "a3", "a4", "a5"],
            "heading": 0.0,
            "instructions": ["Go to the bathroom and clean the toilet."],
            "distance": 6.0,
        }
    ]
    (root / "annotations" / "REVERIE_val_unseen.json").write_text(json.dumps(rev))
    return root


def write_random_features(root, dim: int, name: str = "rand", seed: int = 0) -> Path:
    """Seeded random [36, dim] float32 view features for every viewpoint of ``root`` (a DatasetRoot),
    written as its features file ``{name}.hdf5``."""
    rng = np.random.default_rng(seed)
    items = [(k, rng.standard_normal((36, dim)).astype(np.float32)) for k in root_keys(root)]
    return write_features(root.features_dir() / f"{name}.hdf5", items, {"name": name, "source": "test"})


def labelled_tiny_root(path, dim: int, brains: tuple[str, ...] = ("state", "imagination")):
    """A tiny root (a DatasetRoot) with random view features of width ``dim`` and the R2R labels of
    ``brains`` on every split."""
    from textdreamer.brains.labels import collect_labels
    from textdreamer.data.root import DatasetRoot

    root = DatasetRoot(make_tiny_root(path))
    write_random_features(root, dim)
    for brain in brains:
        collect_labels(root, "R2R", brain, ["train", "val_seen", "val_unseen"])
    return root
