"""Matterport3D navigation graphs: loading, all-pairs shortest paths, headings and candidate views.

Graph rule (as the R2R reference ``load_nav_graphs``): nodes are the ``included`` viewpoints; i--j is
an edge when entry i has ``unobstructed[j]`` and both are included; the weight is the Euclidean
distance between positions ``(pose[3], pose[7], pose[11])``.

Angles follow MatterSim: heading is measured clockwise from +y (``atan2(dx, dy)``), elevation is
``atan2(dz, horizontal distance)``. The 36 views: heading ``(ix % 12) * 30deg``, elevation
``(ix // 12 - 1) * 30deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from ..errors import DataError
from .jsonio import read_json

NUM_VIEWS = 36
VIEW_HEADINGS = np.array([(ix % 12) * math.pi / 6 for ix in range(NUM_VIEWS)])  # [36] radians
VIEW_ELEVATIONS = np.array([(ix // 12 - 1) * math.pi / 6 for ix in range(NUM_VIEWS)])  # [36] radians


def _unit_vectors(heading: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Direction unit vectors [..., 3] for MatterSim heading/elevation (x = sin h, y = cos h)."""
    ce = np.cos(elevation)
    return np.stack([np.sin(heading) * ce, np.cos(heading) * ce, np.sin(elevation)], axis=-1)


_VIEW_DIRS = _unit_vectors(VIEW_HEADINGS, VIEW_ELEVATIONS)  # [36, 3]


def nearest_view(heading: float, elevation: float) -> int:
    """Index of the view whose centre is angularly closest to the direction (heading, elevation)."""
    d = _unit_vectors(np.asarray(heading), np.asarray(elevation))
    return int(np.argmax(_VIEW_DIRS @ d))


def angle_features(rel_heading, rel_elevation) -> np.ndarray:
    """[..., 4] angle feature ``[sin h, cos h, sin e, cos e]`` of angles relative to the agent."""
    rel_heading, rel_elevation = np.asarray(rel_heading), np.asarray(rel_elevation)
    return np.stack([np.sin(rel_heading), np.cos(rel_heading), np.sin(rel_elevation), np.cos(rel_elevation)], -1)


@dataclass
class ScanGraph:
    """One scan's navigation graph with all-pairs shortest paths (computed once at load).

    Attributes:
        viewpoints: included viewpoint ids, node i = viewpoints[i].
        positions: [N, 3] camera positions in metres.
        heights: [N] camera height above the floor.
        neighbors: per node, sorted list of neighbour node indices.
        dist: [N, N] shortest-path metres (inf where unreachable).
        hops: [N, N] shortest-path edge counts (inf where unreachable).
        pred: [N, N] predecessor of j on the shortest path from i (-9999 where none).
    """

    scan: str
    viewpoints: list[str]
    positions: np.ndarray
    heights: np.ndarray
    neighbors: list[list[int]]
    dist: np.ndarray
    hops: np.ndarray
    pred: np.ndarray
    index: dict[str, int] = field(default_factory=dict)
    excluded: set[str] = field(default_factory=set)

    def __post_init__(self):
        self.index = {vp: i for i, vp in enumerate(self.viewpoints)}
        self._neighbor_sets = [set(n) for n in self.neighbors]

    @property
    def num_nodes(self) -> int:
        return len(self.viewpoints)

    @property
    def num_edges(self) -> int:
        return sum(len(n) for n in self.neighbors) // 2

    def __contains__(self, vp: str) -> bool:
        return vp in self.index

    def idx(self, vp: str) -> int:
        return self.index[vp]

    def is_edge(self, a: str, b: str) -> bool:
        return self.index[b] in self._neighbor_sets[self.index[a]]

    def neighbor_ids(self, vp: str) -> list[str]:
        return [self.viewpoints[j] for j in self.neighbors[self.index[vp]]]

    def distance(self, a: str, b: str) -> float:
        return float(self.dist[self.index[a], self.index[b]])

    def shortest_path(self, a: str, b: str) -> list[str]:
        """Viewpoints of the shortest path from a to b, both included."""
        i, j = self.index[a], self.index[b]
        if not np.isfinite(self.dist[i, j]):
            raise ValueError(f"{self.scan}: no path from {a} to {b}")
        out = [j]
        while out[-1] != i:
            out.append(int(self.pred[i, out[-1]]))
        return [self.viewpoints[k] for k in reversed(out)]

    def heading_elevation(self, a: str, b: str) -> tuple[float, float]:
        """Absolute MatterSim heading in [0, 2pi) and elevation from viewpoint a towards b."""
        d = self.positions[self.index[b]] - self.positions[self.index[a]]
        heading = math.atan2(d[0], d[1]) % (2 * math.pi)
        elevation = math.atan2(d[2], math.hypot(d[0], d[1]))
        return heading, elevation

    def candidate_view(self, a: str, b: str) -> int:
        """The view of a (0..35) whose centre is closest to the direction of neighbour b."""
        return nearest_view(*self.heading_elevation(a, b))

    def path_length(self, vps: list[str]) -> float:
        """Sum of shortest-path distances between consecutive viewpoints (TL of the reference)."""
        ix = [self.index[v] for v in vps]
        return float(sum(self.dist[a, b] for a, b in zip(ix[:-1], ix[1:])))


def load_scan_graph(path: str | Path, scan: str | None = None) -> ScanGraph:
    """Load ``{scan}_connectivity.json``; DataError on malformed entries."""
    path = Path(path)
    scan = scan or path.name.replace("_connectivity.json", "")
    data = read_json(path)
    if not isinstance(data, list) or not data:
        raise DataError(path, None, "expected a non-empty list of viewpoint entries")
    n_all = len(data)
    for k, item in enumerate(data):
        for key in ("image_id", "pose", "included", "unobstructed"):
            if not isinstance(item, dict) or key not in item:
                raise DataError(path, f"[{k}].{key}", "missing")
        if not isinstance(item["image_id"], str):
            raise DataError(path, f"[{k}].image_id", f"expected a string, got {item['image_id']!r}"[:200])
        pose = item["pose"]
        if not isinstance(pose, list) or len(pose) != 16:
            got = len(pose) if isinstance(pose, list) else type(pose).__name__
            raise DataError(path, f"{item['image_id']}.pose", f"expected 16 numbers, got {got}")
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in pose):
            raise DataError(path, f"{item['image_id']}.pose", "expected 16 finite numbers")
        unob = item["unobstructed"]
        if not isinstance(unob, list) or len(unob) != n_all:
            got = len(unob) if isinstance(unob, list) else type(unob).__name__
            raise DataError(path, f"{item['image_id']}.unobstructed", f"expected a list of {n_all} entries, got {got}")
    keep = [k for k, item in enumerate(data) if item["included"]]
    if not keep:
        raise DataError(path, None, "no included viewpoints")
    remap = {k: i for i, k in enumerate(keep)}
    vps = [data[k]["image_id"] for k in keep]
    if len(set(vps)) != len(vps):
        raise DataError(path, "image_id", "duplicate viewpoint ids")
    pos = np.array([[data[k]["pose"][3], data[k]["pose"][7], data[k]["pose"][11]] for k in keep], dtype=np.float64)
    heights = np.array([float(data[k].get("height", 1.5)) for k in keep])
    rows, cols = [], []
    for k in keep:
        for j, conn in enumerate(data[k]["unobstructed"]):
            if conn and data[j]["included"] and j != k:
                rows += [remap[k], remap[j]]
                cols += [remap[j], remap[k]]
    n = len(keep)
    neighbors = [set() for _ in range(n)]
    for a, b in zip(rows, cols):
        neighbors[a].add(b)
    rows = [a for a in range(n) for b in sorted(neighbors[a])]
    cols = [b for a in range(n) for b in sorted(neighbors[a])]
    w = np.linalg.norm(pos[rows] - pos[cols], axis=1) if rows else np.zeros(0)
    w = np.maximum(w, 1e-6)  # csgraph treats explicit zeros as missing edges
    adj = csr_matrix((w, (rows, cols)), shape=(n, n))
    dist, pred = shortest_path(adj, method="D", directed=False, return_predecessors=True)
    hops = shortest_path(adj, method="D", directed=False, unweighted=True)
    return ScanGraph(
        scan=scan,
        viewpoints=vps,
        positions=pos,
        heights=heights,
        neighbors=[sorted(s) for s in neighbors],
        dist=dist,
        hops=hops,
        pred=pred.astype(np.int32),
        excluded={item["image_id"] for item in data if not item["included"]},
    )
