"""House layouts: typed rooms on a grid, one viewpoint per cell, doors between adjacent rooms.

A floor is a grid of ``cell_m`` cells. Rooms are rectangles of cells placed one by one, each attached
to an already placed *parent* room chosen under adjacency priors (``catalog.PARENT_PRIOR``: kitchen
next to dining room, bathroom next to bedroom or hallway, hallways as hubs); the parent and the child
share a door (a graph edge between a cell of each across the wall). Rooms that happen to share a wall
get extra doors with a type prior (open-plan pairs get wide openings). Inside a room, viewpoints of
4-adjacent cells are joined, plus some diagonals and two-cell skips. Two floors are joined by a U-shaped
staircase: a ``stairs`` room on the ground floor (bottom viewpoint + mid landing) and one on the upper
floor (top viewpoint) over the same footprint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import catalog
from .config import WorldConfig

Cell = tuple[int, int]


@dataclass
class Room:
    """A rectangle of grid cells on one floor (``cells`` excludes a stairwell void)."""

    id: str
    type: str
    floor: int
    rect: tuple[int, int, int, int]  # x0, y0, width, height in cells
    cells: list[Cell]
    door_cells: set[Cell]  # cells a door may start from
    parent: str | None = None
    vps: list[int] = field(default_factory=list)  # indices into House.viewpoints
    objects: list = field(default_factory=list)  # objects.WorldObject, filled by objects.place_objects

    def bounds_m(self, cell_m: float) -> tuple[float, float, float, float]:
        x0, y0, w, h = self.rect
        return x0 * cell_m, y0 * cell_m, (x0 + w) * cell_m, (y0 + h) * cell_m


@dataclass
class Viewpoint:
    id: str  # 32 hex digits, as MP3D viewpoint ids
    pos: np.ndarray  # [3] camera position in metres
    height: float  # camera height above its floor
    room: str | None  # room id (None for a non-included viewpoint outside)
    floor: int
    cell: Cell
    included: bool = True


@dataclass
class Door:
    """An opening between two rooms: the graph edges that cross it (pairs of viewpoint indices)."""

    rooms: tuple[str, str]
    edges: list[tuple[int, int]]
    kind: str = "door"  # door | opening | stairs


@dataclass
class House:
    scan: str
    floors: int
    rooms: list[Room]
    viewpoints: list[Viewpoint]
    edges: set[tuple[int, int]]  # (i, j), i < j, indices into viewpoints
    doors: list[Door]

    def room(self, rid: str) -> Room:
        return self._rooms[rid]

    def __post_init__(self):
        self._rooms = {r.id: r for r in self.rooms}

    def door_neighbours(self, vp: int) -> list[tuple[int, str]]:
        """Viewpoints across a door from ``vp``: [(other viewpoint, other room id)]."""
        out = []
        for d in self.doors:
            for a, b in d.edges:
                if a == vp:
                    out.append((b, self.viewpoints[b].room))
                elif b == vp:
                    out.append((a, self.viewpoints[a].room))
        return out

    def adjacent_rooms(self, rid: str) -> set[str]:
        return {r for d in self.doors if rid in d.rooms for r in d.rooms if r != rid}


def _choice(rng: np.random.Generator, weights: dict):
    keys = list(weights)
    p = np.array([weights[k] for k in keys], dtype=float)
    return keys[int(rng.choice(len(keys), p=p / p.sum()))]


def _rect_cells(x0, y0, w, h) -> list[Cell]:
    return [(x, y) for y in range(y0, y0 + h) for x in range(x0, x0 + w)]


def _touching_pairs(a: list[Cell], b: set[Cell]) -> list[tuple[Cell, Cell]]:
    """4-adjacent cell pairs (ca in a, cb in b)."""
    return [
        (c, (c[0] + dx, c[1] + dy))
        for c in a
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
        if (c[0] + dx, c[1] + dy) in b
    ]


def floor_program(cfg: WorldConfig, rng: np.random.Generator, floor: int, two_floors: bool) -> list[str]:
    """Room types of one floor in placement order (hubs first)."""
    n = int(rng.integers(cfg.rooms_per_floor_min, cfg.rooms_per_floor_max + 1))
    if floor == 0:
        req = list(catalog.GROUND_REQUIRED if two_floors else catalog.SINGLE_FLOOR_REQUIRED)
        extra = catalog.GROUND_EXTRA
    else:
        req, extra = list(catalog.UPPER_REQUIRED), catalog.UPPER_EXTRA
    req = req[: max(n, 4)]
    if floor == 0 and two_floors:
        req.insert(2, "stairs")
    prog = req + [_choice(rng, extra) for _ in range(max(0, n - len(req)))]
    return sorted(prog, key=lambda t: catalog.PLACEMENT_RANK.get(t, 9))  # stable: keeps draw order within ranks


class _Floor:
    """Placement state of one floor."""

    def __init__(self, floor: int):
        self.floor = floor
        self.owner: dict[Cell, Room] = {}
        self.rooms: list[Room] = []

    def free(self, cells: list[Cell]) -> bool:
        return all(c not in self.owner for c in cells)

    def add(self, room: Room, void: list[Cell] = ()) -> None:
        self.rooms.append(room)
        for c in list(room.cells) + list(void):
            self.owner[c] = room

    def bbox(self) -> tuple[int, int, int, int]:
        xs = [c[0] for c in self.owner] or [0]
        ys = [c[1] for c in self.owner] or [0]
        return min(xs), min(ys), max(xs) + 1, max(ys) + 1


def _candidate_rects(parent: Room, w: int, h: int):
    x0, y0, pw, ph = parent.rect
    for y in range(y0 - h + 1, y0 + ph):  # west and east sides
        yield x0 - w, y
        yield x0 + pw, y
    for x in range(x0 - w + 1, x0 + pw):  # south and north sides
        yield x, y0 - h
        yield x, y0 + ph


def _place(fl: _Floor, rtype: str, rid: str, cfg: WorldConfig, rng: np.random.Generator):
    """Place a room of ``rtype`` next to a parent; returns (room, (parent cell, child cell)) or None."""
    prior = catalog.PARENT_PRIOR.get(rtype, {})
    parents = [r for r in fl.rooms if prior.get(r.type, 0) > 0 and r.door_cells]
    if not parents:
        parents = [r for r in fl.rooms if r.type not in ("stairs", "closet") and r.door_cells]
    shapes = [s for s in catalog.ROOM_SHAPES[rtype] if s[0] * s[1] <= cfg.max_room_cells] or [(1, 1)]
    order = list(rng.permutation(len(parents)))
    weights = np.array([prior.get(parents[i].type, 0.1) for i in order], dtype=float)
    # draw parents by prior weight without replacement
    ranked = []
    idx = list(range(len(order)))
    while idx:
        p = weights[idx] / weights[idx].sum()
        k = idx[int(rng.choice(len(idx), p=p))]
        ranked.append(parents[order[k]])
        idx.remove(k)
    bx0, by0, bx1, by1 = fl.bbox()
    # shapes by preference: drawn with weight ~ cells (bigger rooms first), ties broken by the draw
    w = np.array([a * b for a, b in shapes], dtype=float)
    shape_order = [shapes[int(i)] for i in rng.choice(len(shapes), size=len(shapes), replace=False, p=w / w.sum())]
    for parent in ranked:
        best, best_score = None, -math.inf
        for w, h in shape_order:
            if rng.random() < 0.5:
                w, h = h, w
            for x, y in _candidate_rects(parent, w, h):
                cells = _rect_cells(x, y, w, h)
                if not fl.free(cells):
                    continue
                pairs = [(pc, cc) for cc, pc in _touching_pairs(cells, parent.door_cells)]
                if not pairs:
                    continue
                touching = {fl.owner[n].id for _, n in _touching_pairs(cells, set(fl.owner))}
                grow = (max(bx1, x + w) - min(bx0, x)) * (max(by1, y + h) - min(by0, y)) - (bx1 - bx0) * (by1 - by0)
                score = 1.0 * len(touching) - 0.15 * grow + rng.random()
                if score > best_score:
                    best, best_score = (x, y, w, h, pairs), score
            if best is not None:
                break
        if best is not None:
            x, y, w, h, pairs = best
            cells = _rect_cells(x, y, w, h)
            room = Room(rid, rtype, fl.floor, (x, y, w, h), cells, set(cells), parent=parent.id)
            return room, pairs[int(rng.integers(len(pairs)))]
    return None


def generate_layout(scan: str, cfg: WorldConfig, rng: np.random.Generator) -> House:
    """Draw one house: rooms, viewpoints (one per cell), edges and doors."""
    two = bool(rng.random() < cfg.two_floor_prob)
    floors = [_Floor(0)] + ([_Floor(1)] if two else [])
    rooms: list[Room] = []
    door_cells: list[tuple[str, str, Cell, Cell, str]] = []  # (room a, room b, cell a, cell b, kind)
    stairs_info = None
    for fl in floors:
        prog = floor_program(cfg, rng, fl.floor, two)
        if fl.floor == 0:
            first = prog.pop(0)
            shape = [s for s in catalog.ROOM_SHAPES[first] if s[0] * s[1] <= cfg.max_room_cells][-1]
            cells = _rect_cells(0, 0, *shape)
            root = Room(f"r{len(rooms):02d}", first, 0, (0, 0, *shape), cells, set(cells))
        else:
            low, c0, c1 = stairs_info
            prog.remove("stairs")
            root = Room(f"r{len(rooms):02d}", "stairs", 1, low.rect, [c0], {c0}, parent=low.id)
            door_cells.append((low.id, root.id, c1, c0, "stairs"))
        fl.add(root, void=[c for c in _rect_cells(*root.rect) if c not in root.cells])
        rooms.append(root)
        for rtype in prog:
            placed = _place(fl, rtype, f"r{len(rooms):02d}", cfg, rng)
            if placed is None:
                continue
            room, (pc, cc) = placed
            if rtype == "stairs":  # the door cell is the bottom; the other cell is the mid landing
                c1 = next(c for c in room.cells if c != cc)
                room.door_cells = {cc}
                stairs_info = (room, cc, c1)
            fl.add(room)
            rooms.append(room)
            door_cells.append((room.parent, room.id, pc, cc, "door"))
        if fl.floor == 0 and two and stairs_info is None:  # the stairs could not be placed: one floor only
            floors = floors[:1]
            break
    by_id = {r.id: r for r in rooms}
    # extra doors between rooms sharing a wall
    connected = {frozenset((a, b)) for a, b, *_ in door_cells}
    for fl in floors:
        for i, ra in enumerate(fl.rooms):
            for rb in fl.rooms[i + 1 :]:
                if frozenset((ra.id, rb.id)) in connected or {ra.type, rb.type} & catalog.SINGLE_DOOR:
                    continue
                pairs = _touching_pairs(sorted(ra.door_cells), rb.door_cells)
                if not pairs:
                    continue
                key = frozenset((ra.type, rb.type))
                p = min(1.0, cfg.extra_door_prob * catalog.EXTRA_DOOR.get(key, catalog.DEFAULT_EXTRA_DOOR))
                if rng.random() < p:
                    n_open = min(len(pairs), 2) if key in catalog.OPEN_PLAN else 1
                    for k in rng.permutation(len(pairs))[:n_open]:
                        ca, cb = pairs[int(k)]
                        door_cells.append((ra.id, rb.id, ca, cb, "opening" if n_open > 1 else "door"))
                    connected.add(frozenset((ra.id, rb.id)))
    # viewpoints
    vps: list[Viewpoint] = []
    at: dict[tuple[int, Cell], int] = {}
    for room in rooms:
        for c in room.cells:
            jit = np.clip(rng.normal(0, cfg.jitter_m, 2), -2 * cfg.jitter_m, 2 * cfg.jitter_m)
            height = cfg.camera_height_m + float(rng.normal(0, 0.03))
            z = room.floor * cfg.floor_height_m + height
            if room.type == "stairs" and room.floor == 0 and c not in room.door_cells:
                z += cfg.floor_height_m / 2  # mid landing of the U-shaped staircase
            xy = (np.array(c, dtype=float) + 0.5) * cfg.cell_m + jit
            at[(room.floor, c)] = len(vps)
            room.vps.append(len(vps))
            vps.append(Viewpoint(rng.bytes(16).hex(), np.array([xy[0], xy[1], z]), height, room.id, room.floor, c))
    # edges inside rooms
    edges: set[tuple[int, int]] = set()

    def link(a: int, b: int):
        edges.add((min(a, b), max(a, b)))

    for room in rooms:
        cs = set(room.cells)
        for x, y in room.cells:
            a = at[(room.floor, (x, y))]
            for nb in ((x + 1, y), (x, y + 1)):
                if nb in cs:
                    link(a, at[(room.floor, nb)])
            if {(x + 1, y), (x, y + 1), (x + 1, y + 1)} <= cs:
                if rng.random() < cfg.diagonal_edge_prob:
                    link(a, at[(room.floor, (x + 1, y + 1))])
                if rng.random() < cfg.diagonal_edge_prob:
                    link(at[(room.floor, (x + 1, y))], at[(room.floor, (x, y + 1))])
            for mid, far in ((((x + 1, y)), (x + 2, y)), (((x, y + 1)), (x, y + 2))):
                if mid in cs and far in cs and rng.random() < cfg.skip_edge_prob:
                    link(a, at[(room.floor, far)])
    # edges through doors: the door edge, and (fan) from each door viewpoint to the cells beside
    # the one facing it across the doorway
    doors: dict[frozenset, Door] = {}
    for ra, rb, ca, cb, kind in door_cells:
        fa, fb = by_id[ra].floor, by_id[rb].floor
        key = frozenset((ra, rb))
        if key not in doors:
            doors[key] = Door((ra, rb), [], kind)
        pairs = [(ca, cb)]
        if kind != "stairs":
            step = (cb[0] - ca[0], cb[1] - ca[1])
            side = (step[1], step[0])
            for src, dst, room in ((ca, cb, by_id[rb]), (cb, ca, by_id[ra])):
                for sgn in (1, -1):
                    beside = (dst[0] + sgn * side[0], dst[1] + sgn * side[1])
                    if beside in room.door_cells and rng.random() < cfg.door_fan_prob:
                        pairs.append((src, beside) if room is by_id[rb] else (beside, src))
        for pa, pb in pairs:
            a, b = at[(fa, pa)], at[(fb, pb)]
            link(a, b)
            doors[key].edges.append((a, b))
        if kind == "opening":
            doors[key].kind = "opening"
    # non-included viewpoints outside the house (as the few excluded ones of real scans)
    if rng.random() < cfg.excluded_vp_prob:
        fl = floors[0]
        outside = sorted(
            {
                (c[0] + dx, c[1] + dy)
                for c in fl.owner
                for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
                if (c[0] + dx, c[1] + dy) not in fl.owner
            }
        )
        for k in rng.permutation(len(outside))[: int(rng.integers(1, 4))]:
            c = outside[int(k)]
            xy = (np.array(c, dtype=float) + 0.5) * cfg.cell_m
            vps.append(
                Viewpoint(
                    rng.bytes(16).hex(),
                    np.array([xy[0], xy[1], cfg.camera_height_m]),
                    cfg.camera_height_m,
                    None,
                    0,
                    c,
                    included=False,
                )
            )
            inside = [
                at[(0, n)]
                for n in ((c[0] + 1, c[1]), (c[0] - 1, c[1]), (c[0], c[1] + 1), (c[0], c[1] - 1))
                if (0, n) in at
            ]
            for j in inside:
                link(j, len(vps) - 1)
    return House(scan, len(floors), rooms, vps, edges, list(doors.values()))


def connectivity_entries(house: House, cfg: WorldConfig, rng: np.random.Generator) -> list[dict]:
    """The house as a Matterport3D ``{scan}_connectivity.json`` list (entries sorted by viewpoint id).

    ``unobstructed`` = the graph edges; ``visible`` also holds viewpoints in the same room or across a
    door from a door viewpoint, within ``max_view_m``.
    """
    vps = house.viewpoints
    n = len(vps)
    order = sorted(range(n), key=lambda i: vps[i].id)
    unob = np.zeros((n, n), dtype=bool)
    for a, b in house.edges:
        unob[a, b] = unob[b, a] = True
    vis = unob.copy()
    pos = np.stack([v.pos for v in vps])
    near = np.linalg.norm(pos[:, None] - pos[None], axis=-1) <= cfg.max_view_m
    rooms = np.array([v.room or "" for v in vps])
    same = (rooms[:, None] == rooms[None]) & (rooms[:, None] != "")
    vis |= same & near
    for d in house.doors:
        ra, rb = (house.room(r) for r in d.rooms)
        for a, b in d.edges:
            for src, other in ((a, rb), (b, ra)):
                for j in other.vps:
                    if near[src, j]:
                        vis[src, j] = vis[j, src] = True
    np.fill_diagonal(vis, False)
    out = []
    for i in order:
        v = vps[i]
        yaw = float(rng.uniform(-math.pi, math.pi))
        c, s = round(math.cos(yaw), 6), round(math.sin(yaw), 6)
        x, y, z = (round(float(t), 5) for t in v.pos)
        out.append(
            {
                "image_id": v.id,
                "pose": [c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0],
                "included": v.included,
                "visible": [bool(vis[i, j]) for j in order],
                "unobstructed": [bool(unob[i, j]) for j in order],
                "height": round(v.height, 5),
            }
        )
    return out
