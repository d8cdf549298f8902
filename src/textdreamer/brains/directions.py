"""Egocentric geometry shared by the brains' inputs and labels: view angles, candidate directions.

Relative direction of a neighbour b seen from viewpoint a with agent heading h (MatterSim angles):
``rel = heading(a -> b) - h`` wrapped to (-180, 180] degrees; ``|rel| <= 45``: ahead, ``45 < rel <= 135``:
right (headings grow clockwise), ``-135 <= rel < -45``: left, else behind. An edge whose elevation
exceeds ``STAIR_ELEVATION_DEG`` is "up" or "down" instead (stairs).
"""

from __future__ import annotations

import math

import numpy as np

from ..data.connectivity import VIEW_ELEVATIONS, VIEW_HEADINGS, ScanGraph, angle_features

HEADING_BIN_DEG = 30.0  # brain inputs use the heading snapped to this bin (the 36 views are 30 deg apart)
STAIR_ELEVATION_DEG = 15.0  # |elevation| of an edge above which it is a stair step (up/down)
DIRECTIONS = ("ahead", "left", "right", "behind", "up", "down")  # the order candidates are listed in


def wrap(angle: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(angle + math.pi, 2 * math.pi)
    a = a + 2 * math.pi if a <= 0 else a
    return a - math.pi


def snap_heading(heading: float, bin_deg: float = HEADING_BIN_DEG) -> float:
    """Heading rounded to the nearest multiple of ``bin_deg`` degrees, in [0, 2pi)."""
    step = math.radians(bin_deg)
    return (round(heading / step) * step) % (2 * math.pi)


def heading_bin(heading: float, bin_deg: float = HEADING_BIN_DEG) -> int:
    """Index of the heading's ``bin_deg`` bin (bins centred on multiples of bin_deg)."""
    return int(round((heading % (2 * math.pi)) / math.radians(bin_deg))) % int(round(360 / bin_deg))


def view_angles(heading: float) -> np.ndarray:
    """[36, 4] float32 angle features [sin h, cos h, sin e, cos e] of the 36 views relative to ``heading``."""
    return angle_features(VIEW_HEADINGS - heading, VIEW_ELEVATIONS).astype(np.float32)


def direction_word(graph: ScanGraph, a: str, b: str, heading: float) -> str:
    """ahead/right/behind/left (or up/down for a stair edge) of neighbour b from a at ``heading``."""
    h, e = graph.heading_elevation(a, b)
    if abs(math.degrees(e)) > STAIR_ELEVATION_DEG:
        return "up" if e > 0 else "down"
    rel = math.degrees(wrap(h - heading))
    if abs(rel) <= 45:
        return "ahead"
    if 45 < rel <= 135:
        return "right"
    if -135 <= rel < -45:
        return "left"
    return "behind"


def candidates(graph: ScanGraph, vp: str, heading: float) -> list[tuple[str, str]]:
    """[(neighbour viewpoint, direction word)] of vp's neighbours, ordered by direction word (``DIRECTIONS``
    order), then by the absolute relative heading (closest to straight ahead first), then by id."""
    out = []
    for nb in graph.neighbor_ids(vp):
        h, _ = graph.heading_elevation(vp, nb)
        w = direction_word(graph, vp, nb, heading)
        out.append((DIRECTIONS.index(w), abs(wrap(h - heading)), nb, w))
    return [(nb, w) for _, _, nb, w in sorted(out)]


def move_heading(graph: ScanGraph, path: list[str], step: int, start_heading: float) -> float:
    """The agent's heading at ``path[step]``: the direction of its last move (step 0: the episode heading)."""
    for t in range(step, 0, -1):
        if path[t] != path[t - 1]:
            return graph.heading_elevation(path[t - 1], path[t])[0]
    return start_heading
