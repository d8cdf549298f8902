"""Objects in rooms and what each of the 36 views of a viewpoint sees of them (REVERIE boxes).

Camera: the R2R/MatterSim one, 640x480 pixels, vertical field of view 60 deg, so the focal length is
``240 / tan(30 deg)`` pixels. View ``ix`` looks at heading ``(ix % 12) * 30 deg`` (clockwise from +y)
and elevation ``(ix // 12 - 1) * 30 deg``. An object is a camera-facing box of its kind's width and
height; a view sees it when its projected box, clipped to the image, is at least ``min_box_px`` wide
and high, it lies in front of the camera and within ``max_view_m``.

Partial observability: a viewpoint sees the objects of its own room and, standing at a door (an end
of a door edge), the objects of the room behind it inside a cone through the doorway (optionally
also from across the room, through a narrower cone). Nothing two rooms away is ever visible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..data.connectivity import NUM_VIEWS, VIEW_ELEVATIONS, VIEW_HEADINGS
from . import catalog
from .config import WorldConfig
from .layout import House

IMAGE_W, IMAGE_H = 640, 480
FOCAL_PX = (IMAGE_H / 2) / math.tan(math.radians(30))
DOOR_HALF_WIDTH_M = 0.45  # half the width of a doorway: sets how much of the next room a viewpoint sees

# Camera axes per view [36, 3]: forward, right, up (MatterSim heading: x = sin h, y = cos h).
_CH, _SH = np.cos(VIEW_HEADINGS), np.sin(VIEW_HEADINGS)
_CE, _SE = np.cos(VIEW_ELEVATIONS), np.sin(VIEW_ELEVATIONS)
FORWARD = np.stack([_SH * _CE, _CH * _CE, _SE], -1)
RIGHT = np.stack([_CH, -_SH, np.zeros(NUM_VIEWS)], -1)
UP = np.stack([-_SH * _SE, -_CH * _SE, _CE], -1)


@dataclass
class WorldObject:
    id: str  # numeric string, unique in its scan (as REVERIE objIds)
    kind: catalog.ObjectKind
    attribute: str
    room: str  # room id
    pos: np.ndarray  # [3] centre in metres

    @property
    def label(self) -> str:
        """``"red sofa"``."""
        return catalog.label(self.attribute, self.kind.category)

    @property
    def name(self) -> str:
        """REVERIE name (``dining#table``)."""
        return self.kind.reverie_name


@dataclass
class Detection:
    """One object seen in one view."""

    obj: WorldObject
    view: int  # 0..35
    box: tuple[int, int, int, int]  # x, y, w, h in pixels (clipped to the image)
    through_door: bool  # the object is in the room behind a door

    @property
    def area(self) -> int:
        return self.box[2] * self.box[3]


def place_objects(house: House, cfg: WorldConfig, rng: np.random.Generator) -> list[WorldObject]:
    """Draw objects per room (categories by room type, one attribute each) and place them in 3-D."""
    objs: list[WorldObject] = []
    for room in house.rooms:
        table = dict(catalog.ROOM_OBJECTS[room.type])
        n = int(rng.integers(cfg.objects_per_room_min, cfg.objects_per_room_max + 1))
        n = min(len(table), n + int(round(cfg.objects_per_extra_cell * (len(room.cells) - 1))))
        x0, y0, x1, y1 = room.bounds_m(cfg.cell_m)
        vp_xy = np.array([house.viewpoints[i].pos[:2] for i in room.vps])
        for _ in range(n):
            keys = list(table)
            p = np.array([table[k] for k in keys], dtype=float)
            cat = keys[int(rng.choice(len(keys), p=p / p.sum()))]
            del table[cat]
            kind = catalog.KINDS[cat]
            inset = min(0.35, (x1 - x0) / 4, (y1 - y0) / 4)
            for _try in range(12):  # keep objects off the camera positions
                xy = np.array([rng.uniform(x0 + inset, x1 - inset), rng.uniform(y0 + inset, y1 - inset)])
                if np.min(np.linalg.norm(vp_xy - xy, axis=1)) > 0.6:
                    break
            z = room.floor * cfg.floor_height_m + kind.centre_z()
            attr = kind.attributes[int(rng.integers(len(kind.attributes)))] if kind.attributes else ""
            obj = WorldObject(str(len(objs) + 1), kind, attr, room.id, np.array([xy[0], xy[1], z]))
            room.objects.append(obj)
            objs.append(obj)
    return objs


def candidate_objects(house: House, vp: int, cfg: WorldConfig) -> list[tuple[WorldObject, bool]]:
    """Objects a viewpoint may see: its room's, and through each door of its room a cone of the next room.

    At a door's own viewpoint the cone is ``door_cone_deg`` around the door edge. With
    ``see_through_doors_from_afar`` other viewpoints of the room see through the doorway too, in a cone
    centred on the door (the midpoint of a door edge) of half-angle ``atan(DOOR_HALF_WIDTH_M /
    distance to the door)`` (a far doorway subtends less). Only objects beyond the doorway count.
    Returns [(object, through_door)].
    """
    v = house.viewpoints[vp]
    out = [(o, False) for o in house.room(v.room).objects]
    seen = {o.id for o, _ in out}
    for d in house.doors:
        if v.room not in d.rooms:
            continue
        other = d.rooms[1] if d.rooms[0] == v.room else d.rooms[0]
        if other == v.room:
            continue
        for a, b in d.edges:
            if house.viewpoints[a].room != v.room:
                a, b = b, a
            mid = (house.viewpoints[a].pos[:2] + house.viewpoints[b].pos[:2]) / 2
            to_door = mid - v.pos[:2]
            dist = float(np.linalg.norm(to_door))
            if a == vp:
                half = math.radians(cfg.door_cone_deg)
                axis = house.viewpoints[b].pos[:2] - v.pos[:2]
            elif cfg.see_through_doors_from_afar:
                half = min(math.radians(cfg.door_cone_deg), math.atan2(DOOR_HALF_WIDTH_M, max(dist, 1e-6)))
                axis = to_door
            else:
                continue
            axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
            for o in house.room(other).objects:
                off = o.pos[:2] - v.pos[:2]
                if (
                    o.id not in seen
                    and float(off @ axis) >= math.cos(half) * float(np.linalg.norm(off))
                    and float(off @ axis) > dist
                ):
                    out.append((o, True))
                    seen.add(o.id)
    return out


def view_detections(house: House, vp: int, cfg: WorldConfig) -> list[list[Detection]]:
    """What each view of viewpoint ``vp`` sees: [36][detections], largest box first."""
    cands = candidate_objects(house, vp, cfg)
    views: list[list[Detection]] = [[] for _ in range(NUM_VIEWS)]
    if not cands:
        return views
    cam = house.viewpoints[vp].pos
    d = np.stack([o.pos for o, _ in cands]) - cam  # [K, 3]
    size = np.array([[o.kind.width, o.kind.height] for o, _ in cands])  # [K, 2]
    depth = d @ FORWARD.T  # [K, 36]
    safe = np.maximum(depth, 1e-6)
    px = IMAGE_W / 2 + FOCAL_PX * (d @ RIGHT.T) / safe
    py = IMAGE_H / 2 - FOCAL_PX * (d @ UP.T) / safe
    hw = FOCAL_PX * size[:, :1] / 2 / safe
    hh = FOCAL_PX * size[:, 1:] / 2 / safe
    x1, x2 = np.clip(px - hw, 0, IMAGE_W), np.clip(px + hw, 0, IMAGE_W)
    y1, y2 = np.clip(py - hh, 0, IMAGE_H), np.clip(py + hh, 0, IMAGE_H)
    near = (np.linalg.norm(d, axis=1) <= cfg.max_view_m)[:, None]
    ok = near & (depth > 0.3) & (x2 - x1 >= cfg.min_box_px) & (y2 - y1 >= cfg.min_box_px)
    for k, ix in zip(*np.nonzero(ok)):
        bx, by = int(math.floor(x1[k, ix])), int(math.floor(y1[k, ix]))
        bw = min(int(math.ceil(x2[k, ix])), IMAGE_W) - bx
        bh = min(int(math.ceil(y2[k, ix])), IMAGE_H) - by
        views[int(ix)].append(Detection(cands[k][0], int(ix), (bx, by, bw, bh), cands[k][1]))
    for dets in views:
        dets.sort(key=lambda t: (-t.area, int(t.obj.id)))
    return views


def reverie_entry(views: list[list[Detection]]) -> dict:
    """``{objId: {"name", "visible_pos": [view ix], "bbox2d": [[x, y, w, h] per visible view]}}``."""
    out: dict[str, dict] = {}
    for ix, dets in enumerate(views):
        for det in dets:
            e = out.setdefault(det.obj.id, {"name": det.obj.name, "visible_pos": [], "bbox2d": []})
            e["visible_pos"].append(ix)
            e["bbox2d"].append(list(det.box))
    return out
