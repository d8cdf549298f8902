"""A simulated BLIP + DETR captioner: per-view captions in the LangNav format, imperfect on purpose.

Per view ``"0".."35"``: ``{"global_cap": str, "dense_cap": [{"obj_class", "coordinates": "x1 y1 x2 y2",
"confidence": "0.87", "caption"}]}``. The global caption says which room the view shows and its
largest objects ("a kitchen with a white fridge next to a wooden table"); a level view facing a door
describes the room behind it ("a hallway seen through a doorway"). Dense captions cover the largest
boxes of the view with a confidence that grows with box size.

Imperfections (rates in WorldConfig): small objects missed (``caption_miss_small_rate``), a wrong
room word (``caption_room_error_rate``, a confusable type: kitchen -> dining room), hallucinated
dense captions (``caption_hallucination_rate``), attributes named only sometimes
(``caption_attribute_prob``), and the captioner's own words (detector classes such as "couch").
"""

from __future__ import annotations

import math

import numpy as np

from ..data.connectivity import NUM_VIEWS, VIEW_HEADINGS
from . import catalog
from .config import WorldConfig
from .layout import House
from .objects import IMAGE_H, IMAGE_W, Detection

GLOBAL_ONE = [
    "a {room} with a {o1}",
    "a photo of a {room} with a {o1}",
    "there is a {o1} in the {room}",
    "a {o1} in a {room}",
    "a {room} filled with furniture and a {o1}",
    "a view of a {room} with a {o1}",
    "a blurry photo of a {o1} in a {room}",
]
GLOBAL_TWO = [
    "a {room} with a {o1} and a {o2}",
    "a {room} with a {o1} next to a {o2}",
    "a photo of a {room} with a {o1} and a {o2}",
    "there is a {o1} and a {o2} in the {room}",
    "a {o1} and a {o2} in a {room}",
    "a view of a {o1} and a {o2}",
]
GLOBAL_DOOR = [
    "a {room} seen through a doorway",
    "a doorway leading to a {room}",
    "an open door to a {room}",
    "a view into a {room} through a door",
    "a door leading into a {room}",
]
GLOBAL_DOOR_OBJ = [
    "a doorway leading to a {room} with a {o1}",
    "a {o1} in a {room} seen through a doorway",
    "an open door to a {room} with a {o1}",
]
GLOBAL_STAIRS = ["a staircase leading {dir}", "a set of stairs going {dir}", "a view of the stairs going {dir}"]
GLOBAL_EMPTY = {
    0: ["a {floor} floor in a {room}", "a close up of a {floor} floor", "the floor of a {room}"],
    1: [
        "a {room} with white walls",
        "an empty {room}",
        "a wall in a {room}",
        "a white wall with a door",
        "a {room} with a window",
    ],
    2: [
        "a white ceiling in a {room}",
        "a ceiling with a light",
        "the ceiling of a {room}",
        "a ceiling with recessed lights",
    ],
}
FLOORS = ["wooden", "tiled", "carpeted", "white"]
DENSE = [
    "a {o} in a {room}",
    "a close up of a {o}",
    "a {o} next to a {o2}",
    "a blurry photo of a {o}",
    "a {o} against a wall",
    "a {o} in a room",
]


def article(phrase: str) -> str:
    return "an" if phrase[:1].lower() in "aeiou" else "a"


def _fix_articles(text: str) -> str:
    """Turn 'a' into 'an' before a vowel."""
    words = text.split(" ")
    for i in range(len(words) - 1):
        if words[i] in ("a", "an") and words[i + 1]:
            words[i] = article(words[i + 1])
    return " ".join(words)


class Captioner:
    """Captions of all views of a house, drawn from one generator (deterministic per house)."""

    def __init__(self, house: House, cfg: WorldConfig, rng: np.random.Generator):
        self.house, self.cfg, self.rng = house, cfg, rng

    def _pick(self, options: list[str]) -> str:
        return options[int(self.rng.integers(len(options)))]

    def room_word(self, rtype: str) -> str:
        if self.rng.random() < self.cfg.caption_room_error_rate:
            return self._pick(catalog.CONFUSABLE_ROOMS[rtype])
        return catalog.CAPTION_ROOM_WORD[rtype]

    def object_word(self, det: Detection) -> str:
        k = det.obj.kind
        if det.obj.attribute and self.rng.random() < self.cfg.caption_attribute_prob:
            return det.obj.label
        return self._pick([k.category, k.detector, *k.synonyms])

    def _door_views(self, vp: int) -> dict[int, tuple[str, float]]:
        """Level views (12..23) facing a door: {view ix: (room id behind, elevation sign)}."""
        v = self.house.viewpoints[vp]
        out = {}
        for u, rid in self.house.door_neighbours(vp):
            if rid == v.room:
                continue
            d = self.house.viewpoints[u].pos - v.pos
            h = math.atan2(d[0], d[1]) % (2 * math.pi)
            diff = np.abs((VIEW_HEADINGS[12:24] - h + math.pi) % (2 * math.pi) - math.pi)
            out[12 + int(np.argmin(diff))] = (rid, float(np.sign(d[2])) if abs(d[2]) > 0.5 else 0.0)
        return out

    def view_captions(self, vp: int, views: list[list[Detection]]) -> dict:
        """``{"0".."35": {"global_cap", "dense_cap"}}`` for one viewpoint, from its detections."""
        own_type = self.house.room(self.house.viewpoints[vp].room).type
        doors = self._door_views(vp)
        out = {}
        for ix in range(NUM_VIEWS):
            dets = [
                d
                for d in views[ix]
                if not (d.area < self.cfg.caption_small_px and self.rng.random() < self.cfg.caption_miss_small_rate)
            ]
            out[str(ix)] = {
                "global_cap": _fix_articles(self._global(ix, dets, own_type, doors.get(ix))),
                "dense_cap": self._dense(dets, own_type),
            }
        return out

    def _global(self, ix: int, dets: list[Detection], own_type: str, door) -> str:
        own = [d for d in dets if not d.through_door]
        if door is not None:
            rid, up = door
            rtype = self.house.room(rid).type
            if rtype == "stairs" or own_type == "stairs":
                return self._pick(GLOBAL_STAIRS).format(dir="up" if up > 0 else "down" if up < 0 else "up")
            behind = [d for d in dets if d.through_door and d.obj.room == rid]
            room = self.room_word(rtype)
            if behind and self.rng.random() < 0.6:
                return self._pick(GLOBAL_DOOR_OBJ).format(room=room, o1=self.object_word(behind[0]))
            return self._pick(GLOBAL_DOOR).format(room=room)
        room = self.room_word(own_type)
        if len(own) >= 2 and self.rng.random() < 0.6:
            return self._pick(GLOBAL_TWO).format(room=room, o1=self.object_word(own[0]), o2=self.object_word(own[1]))
        if own:
            return self._pick(GLOBAL_ONE).format(room=room, o1=self.object_word(own[0]))
        return self._pick(GLOBAL_EMPTY[ix // 12]).format(room=room, floor=self._pick(FLOORS))

    def _dense(self, dets: list[Detection], own_type: str) -> list[dict]:
        out = []
        for _k, det in enumerate(dets[: self.cfg.max_dense_caps]):
            x, y, w, h = det.box
            frac = det.area / (IMAGE_W * IMAGE_H)
            conf = float(np.clip(0.3 + 0.62 * (1 - math.exp(-8 * frac)) + self.rng.normal(0, 0.05), 0.30, 0.95))
            others = [d for d in dets if d.obj.id != det.obj.id]
            rtype = self.house.room(det.obj.room).type
            tmpl = self._pick(DENSE if others else DENSE[:2] + DENSE[3:])
            cap = tmpl.format(
                o=self.object_word(det),
                room=catalog.CAPTION_ROOM_WORD[rtype],
                o2=self.object_word(others[0]) if others else "",
            )
            out.append(
                {
                    "obj_class": det.obj.kind.detector,
                    "coordinates": f"{x} {y} {x + w - 1} {y + h - 1}",
                    "confidence": f"{conf:.2f}",
                    "caption": _fix_articles(cap),
                }
            )
        if self.rng.random() < self.cfg.caption_hallucination_rate:
            cls = self._pick(catalog.HALLUCINATED)
            w, h = int(self.rng.integers(40, 300)), int(self.rng.integers(40, 300))
            x, y = int(self.rng.integers(0, IMAGE_W - w)), int(self.rng.integers(0, IMAGE_H - h))
            out.append(
                {
                    "obj_class": cls,
                    "coordinates": f"{x} {y} {x + w - 1} {y + h - 1}",
                    "confidence": f"{self.rng.uniform(0.30, 0.45):.2f}",
                    "caption": _fix_articles(f"a blurry photo of a {cls}"),
                }
            )
        return out
