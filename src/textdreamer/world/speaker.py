"""The SYN speaker: an R2R-like instruction for a path, segment by segment, with its alignment.

A path of viewpoints ``p_0..p_{n-1}`` is cut into segments: one per room the path walks through
(consecutive stairs rooms count as one flight), a room run is split again at a sharp turn, then
segments are merged (the adjacent pair with the fewest moves first) down to ``min_segments`` or
``min_segments + 1`` (drawn per instruction; never above ``max_segments``) or split up to
``min_segments``. Each segment is a sentence built from acts computed from geometry: the turn at
its first move relative to the agent's heading (MatterSim heading, clockwise from +y: a positive
difference is a right turn), leaving/entering rooms, stairs up/down, passing a landmark visible
along the way (with its side), and for the last one stopping at the goal's landmark (the nearest
object of the goal room visible from the goal). Phrasing varies (several templates per act,
synonyms of rooms and objects; a terse, normal or verbose speaker style per instruction).

Alignment: segment k covers path steps ``[first, last]`` (the steps where the agent acts on it);
spans are contiguous and cover ``0..n-1``; the last segment holds the final (stop) step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import catalog
from .config import WorldConfig
from .layout import House
from .objects import WorldObject

TURN_WORDS = {
    "left": ["turn left", "go left", "make a left", "take a left"],
    "right": ["turn right", "go right", "make a right", "take a right"],
    "slight left": ["bear left", "turn slightly left", "veer left"],
    "slight right": ["bear right", "turn slightly right", "veer right"],
    "around": ["turn around", "turn back", "make a u-turn"],
}
WALK = ["walk", "go", "head", "move"]
EXIT = ["exit the {r}", "leave the {r}", "walk out of the {r}", "go out of the {r}", "step out of the {r}"]
ENTER = ["enter the {r}", "go into the {r}", "walk into the {r}", "step into the {r}", "head into the {r}"]
THROUGH = ["{w} through the {r}", "{w} across the {r}", "cross the {r}", "continue through the {r}"]
HALL = ["{w} down the {r}", "{w} along the {r}", "follow the {r}"]
FORWARD = ["{w} forward", "{w} straight ahead", "keep going", "continue forward"]
PASS = ["past the {o}", "passing the {o}", "by the {o}"]
PASS_SIDE = ["with the {o} on your {s}", "keeping the {o} on your {s}"]
UP = ["go up the {st}", "walk up the {st}", "climb the {st}", "take the {st} up", "head upstairs"]
DOWN = ["go down the {st}", "walk down the {st}", "take the {st} down", "head downstairs", "descend the {st}"]
STOP_AT = [
    "stop next to the {o}",
    "wait by the {o}",
    "stop in front of the {o}",
    "stop near the {o}",
    "stop when you reach the {o}",
    "wait next to the {o}",
]
STOP_ROOM_AT = ["stop in the {r} next to the {o}", "wait in the {r} by the {o}", "stop in the {r} near the {o}"]
STOP_ROOM = ["stop in the {r}", "stop just inside the {r}", "wait in the {r}", "stop once you are in the {r}"]
THEN = ["Then", "Next,", "After that,", "Now", "", "", "", "", ""]
# Speaker styles, one drawn per instruction (terse, normal, verbose): (weight, {"landmark": multiplier
# of WorldConfig.landmark_prob, "through": chance of describing the walk through a room when the
# segment also crosses a door, "max_landmarks": landmarks passed per instruction, at most}).
STYLES = [
    (0.4, {"landmark": 0.6, "through": 0.1, "max_landmarks": 1}),
    (0.4, {"landmark": 1.0, "through": 0.35, "max_landmarks": 1}),
    (0.2, {"landmark": 1.4, "through": 0.7, "max_landmarks": 2}),
]


def wrap(a: float) -> float:
    """Angle in (-pi, pi]."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def turn_class(rel: float) -> str | None:
    """Turn word for a heading change (radians, positive = clockwise = right); None when straight."""
    d = math.degrees(abs(rel))
    if d < 25:
        return None
    side = "right" if rel > 0 else "left"
    if d < 60:
        return f"slight {side}"
    return side if d < 140 else "around"


def side_of(heading: float, src: np.ndarray, target: np.ndarray) -> str | None:
    """'left'/'right' of ``target`` for someone at ``src`` walking along ``heading``; None if ahead/behind."""
    d = target[:2] - src[:2]
    rel = wrap(math.atan2(d[0], d[1]) - heading)
    if 30 <= abs(math.degrees(rel)) <= 150:
        return "right" if rel > 0 else "left"
    return None


@dataclass
class Segment:
    moves: list[int]  # move i goes path[i] -> path[i+1]
    stop: bool = False  # holds the final step
    landmarks: list[str] = field(default_factory=list)  # object ids it mentions

    def span(self, n: int) -> list[int]:
        first = self.moves[0] if self.moves else n - 1
        last = n - 1 if self.stop else self.moves[-1]
        return [first, last]


class Speaker:
    """Describes paths of one house. ``visible[vp]`` = ids of objects visible from viewpoint vp."""

    def __init__(self, house: House, visible: dict[int, set[str]], cfg: WorldConfig):
        self.house, self.visible, self.cfg = house, visible, cfg
        self.objects = {o.id: o for r in house.rooms for o in r.objects}

    # ---- geometry ----------------------------------------------------------------------------------
    def _moves(self, path: list[int], start_heading: float):
        vps = self.house.viewpoints
        heads, rels, kinds = [], [], []
        cur = start_heading
        for a, b in zip(path[:-1], path[1:]):
            d = vps[b].pos - vps[a].pos
            h = math.atan2(d[0], d[1]) % (2 * math.pi)
            heads.append(h)
            rels.append(wrap(h - cur))
            cur = h
            kinds.append(
                "up" if d[2] > 0.5 else "down" if d[2] < -0.5 else "door" if vps[a].room != vps[b].room else "walk"
            )
        return heads, rels, kinds

    def _room_type(self, vp: int) -> str:
        return self.house.room(self.house.viewpoints[vp].room).type

    def segments(self, path: list[int], rels: list[float], kinds: list[str], rng: np.random.Generator) -> list[Segment]:
        """Cut the moves into segments (see the module docstring); the last one holds the stop."""
        n = len(path)
        segs: list[list[int]] = []
        for i in range(n - 1):
            prev_room = self.house.viewpoints[path[i - 1]].room if i else None
            room = self.house.viewpoints[path[i]].room
            both_stairs = i and self._room_type(path[i]) == "stairs" == self._room_type(path[i - 1])
            new_room = i == 0 or (room != prev_room and not both_stairs)
            sharp = (
                i > 0
                and kinds[i] == "walk"
                and turn_class(rels[i]) in ("left", "right", "around")
                and len(segs[-1]) >= 1
                and kinds[i - 1] == "walk"
            )
            if new_room or sharp:
                segs.append([i])
            else:
                segs[-1].append(i)
        out = [Segment(s) for s in segs]
        if self.house.viewpoints[path[-1]].room != self.house.viewpoints[path[-2]].room:
            out.append(Segment([], stop=True))
        else:
            out[-1].stop = True
        lo, hi = self.cfg.min_segments, self.cfg.max_segments
        hi = int(rng.integers(lo, min(hi, lo + 1) + 1))  # speakers group rooms: lo or lo + 1 sentences
        while len(out) > hi:  # merge the adjacent pair with the fewest moves
            k = min(range(len(out) - 1), key=lambda j: (len(out[j].moves) + len(out[j + 1].moves), j))
            out[k] = Segment(out[k].moves + out[k + 1].moves, stop=out[k + 1].stop)
            del out[k + 1]
        while len(out) < lo:  # split the longest segment with 2+ moves
            cands = [j for j, s in enumerate(out) if len(s.moves) >= 2]
            if not cands:
                break
            k = max(cands, key=lambda j: (len(out[j].moves), -j))
            m = out[k].moves
            cut = len(m) // 2 if len(m) > 2 else 1
            out[k : k + 1] = [Segment(m[:cut]), Segment(m[cut:], stop=out[k].stop)]
        return out

    # ---- words -------------------------------------------------------------------------------------
    @staticmethod
    def _pick(rng, options):
        return options[int(rng.integers(len(options)))]

    def _room(self, rid: str, rng) -> str:
        return self._pick(rng, catalog.ROOM_SYNONYMS[self.house.room(rid).type])

    def _obj(self, o: WorldObject, rng, attr_prob: float = 0.75) -> str:
        words = [o.kind.category, *o.kind.synonyms]
        word = words[0] if rng.random() < 0.7 else self._pick(rng, words)
        return f"{o.attribute} {word}" if o.attribute and rng.random() < attr_prob else word

    def goal_landmark(self, path: list[int]) -> WorldObject | None:
        """The goal room's object visible from the goal viewpoint that is nearest to it."""
        goal = self.house.viewpoints[path[-1]]
        cands = [o for o in self.house.room(goal.room).objects if o.id in self.visible[path[-1]]]
        if not cands:
            return None
        return min(cands, key=lambda o: (float(np.linalg.norm(o.pos[:2] - goal.pos[:2])), int(o.id)))

    def _pass_landmark(self, seg: Segment, path: list[int], exclude: set[str], rng) -> WorldObject | None:
        """A salient object of the segment's rooms visible along it (not the goal's)."""
        vps = [path[i] for i in seg.moves]
        rooms = {self.house.viewpoints[v].room for v in vps}
        seen = set().union(*(self.visible[v] for v in vps)) if vps else set()
        cands = [
            self.objects[i]
            for i in sorted(seen, key=int)
            if i not in exclude and self.objects[i].room in rooms and self.objects[i].kind.mount != "ceiling"
        ]
        if not cands:
            return None
        w = np.array([o.kind.width * o.kind.height for o in cands]) + 0.3
        return cands[int(rng.choice(len(cands), p=w / w.sum()))]

    def _segment_text(
        self, seg: Segment, k: int, path, heads, rels, kinds, goal_obj, used: set[str], style: dict, rng
    ) -> str:
        vps = self.house.viewpoints
        clauses: list[str] = []  # verb phrases, joined with commas and a final "and"
        moved = False  # a clause says where to walk
        walk = self._pick(rng, WALK)
        if seg.moves:
            i0 = seg.moves[0]
            turn = turn_class(rels[i0])
            if turn and turn.startswith("slight") and rng.random() < 0.5:
                turn = None  # speakers often leave slight turns out
            if turn and (kinds[i0] not in ("up", "down") or turn == "around"):
                clauses.append(self._pick(rng, TURN_WORDS[turn]))
            mk = [kinds[i] for i in seg.moves]
            room0 = vps[path[i0]].room
            last = seg.moves[-1]
            end_room = vps[path[last + 1]].room
            if any(m in ("up", "down") for m in mk):
                up = sum(1 for m in mk if m == "up") >= sum(1 for m in mk if m == "down")
                st = self._pick(rng, ["stairs", "staircase", "steps"])
                c = self._pick(rng, UP if up else DOWN).format(st=st)
                if self._room_type(path[last + 1]) != "stairs" and rng.random() < 0.6:
                    c += " " + self._pick(rng, ["into the {r}", "to the {r}"]).format(r=self._room(end_room, rng))
                clauses.append(c)
                moved = True
            else:
                rtype = self.house.room(room0).type
                n_in = sum(1 for m in mk if m == "walk")
                lm = None
                if n_in and len(used) < style["max_landmarks"] and rng.random() < style["landmark"]:
                    lm = self._pass_landmark(seg, path, used | ({goal_obj.id} if goal_obj else set()), rng)
                if n_in and (lm is not None or end_room == room0 or rng.random() < style["through"]):
                    tmpl = HALL if rtype == "hallway" and rng.random() < 0.7 else THROUGH
                    if k == 0 and rng.random() < 0.4:
                        tmpl = FORWARD
                    c = self._pick(rng, tmpl).format(w=walk, r=self._room(room0, rng))
                    if lm is not None:
                        used.add(lm.id)
                        seg.landmarks.append(lm.id)
                        near = min(seg.moves, key=lambda i: float(np.linalg.norm(vps[path[i]].pos[:2] - lm.pos[:2])))
                        side = side_of(heads[near], vps[path[near]].pos, lm.pos)
                        if side and rng.random() < 0.35:
                            c += " " + self._pick(rng, PASS_SIDE).format(o=self._obj(lm, rng), s=side)
                        else:
                            c += " " + self._pick(rng, PASS).format(o=self._obj(lm, rng))
                    clauses.append(c)
                    moved = True
                if end_room != room0:
                    door_i = next(i for i in seg.moves if vps[path[i + 1]].room != vps[path[i]].room)
                    turn_d = turn_class(rels[door_i]) if door_i != i0 else None
                    if turn_d in ("left", "right"):
                        c = f"turn {turn_d} into the {self._room(end_room, rng)}"
                        if clauses and not moved:  # two turns in a row: "bear right, then turn left into ..."
                            c = "then " + c
                        clauses.append(c)
                    elif n_in == 0 and rng.random() < 0.5:
                        c = self._pick(rng, EXIT).format(r=self._room(room0, rng))
                        if rng.random() < 0.6:
                            c += f" into the {self._room(end_room, rng)}"
                        clauses.append(c)
                    else:
                        clauses.append(self._pick(rng, ENTER).format(r=self._room(end_room, rng)))
                    moved = True
                if not moved and not seg.stop:
                    clauses.append(self._pick(rng, FORWARD).format(w=walk))
        if seg.stop:
            goal_room = vps[path[-1]].room
            if goal_obj is not None:
                seg.landmarks.append(goal_obj.id)
                o = self._obj(goal_obj, rng, attr_prob=0.85)
                tmpl = STOP_ROOM_AT if not seg.moves and rng.random() < 0.5 else STOP_AT
                clauses.append(self._pick(rng, tmpl).format(o=o, r=self._room(goal_room, rng)))
            else:
                clauses.append(self._pick(rng, STOP_ROOM).format(r=self._room(goal_room, rng)))
        text = clauses[0] if len(clauses) == 1 else ", ".join(clauses[:-1]) + " and " + clauses[-1]
        if k > 0:
            conn = self._pick(rng, THEN)
            if conn:
                text = f"{conn} {text}"
        return text[0].upper() + text[1:] + "."

    def describe(self, path: list[int], start_heading: float, rng: np.random.Generator) -> dict:
        """One instruction: ``{"text", "sub_instructions": [{"text", "span"}], "landmarks": [[ids]], "goal_obj"}``."""
        heads, rels, kinds = self._moves(path, start_heading)
        segs = self.segments(path, rels, kinds, rng)
        goal_obj = self.goal_landmark(path)
        used: set[str] = set()
        style = STYLES[int(rng.choice(len(STYLES), p=[w for w, _ in STYLES]))][1]
        style = {**style, "landmark": min(1.0, style["landmark"] * self.cfg.landmark_prob)}
        texts = [
            self._segment_text(s, k, path, heads, rels, kinds, goal_obj, used, style, rng) for k, s in enumerate(segs)
        ]
        n = len(path)
        subs = [{"text": t, "span": s.span(n)} for t, s in zip(texts, segs)]
        return {
            "text": " ".join(texts),
            "sub_instructions": subs,
            "landmarks": [s.landmarks for s in segs],
            "goal_obj": goal_obj.id if goal_obj else None,
        }
