"""The dynamic topological graph map of one episode (DUET ``GraphMap``), kept on the host.

Nodes are the viewpoints the agent has visited plus every navigable neighbour it has seen from them.
Edges are the ones observed so far (visited node -> each of its candidates, Euclidean metres); the
map keeps all-pairs shortest paths over them (``dist`` metres, ``hops`` edges of that path and the
first hop ``next``), updated incrementally edge by edge (exact: a new edge (a, b, w) can only
shorten x->y through x..a-b..y or x..b-a..y).

Node embeddings are not stored here. Each step the rollout writes the step's tokens into a
*slot bank* (one slot for the panorama mean, one per candidate token) and the map records, per node,
which slots it averages: a visited node = its panorama mean at its last visit (DUET ``rewrite``); an
unvisited node = the running mean of the candidate tokens of every visit that saw it. The model then
gathers ``bank[sources] * weights`` in one batched op (no Python loop over nodes in ``forward``).

:func:`collate_graph_maps` turns B maps into the padded tensors of the sequence ``[STOP] + nodes``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..data.connectivity import ScanGraph, angle_features

MAX_DIST = 30.0  # metres scale of the distance features (DUET MAX_DIST)
MAX_HOPS = 10.0  # hop scale of the hop feature (DUET MAX_STEP)
POS_DIM = 7  # [sin h, cos h, sin e, cos e, euclid/30, graph dist/30, hops/10]


class GraphMap:
    """Partial graph of one episode.

    Args:
        graph: the scan graph (only node positions are read: the agent sees where candidates are).
        start_vp: the start viewpoint (node 0).
    """

    def __init__(self, graph: ScanGraph, start_vp: str, capacity: int = 32):
        self.graph = graph
        self.start_vp = start_vp
        self.nodes: list[str] = []
        self.index: dict[str, int] = {}
        self.step_ids: list[int] = []  # per node: t+1 of its last visit, 0 while unvisited
        self.sources: list[list[int]] = []  # per node: slot ids whose mean is its embedding
        self.stop_probs: dict[str, float] = {}  # visited vp -> STOP probability recorded there
        self.visit_order: list[str] = []  # viewpoints where a decision was made, in order
        self._cap = capacity
        self._dist = np.full((capacity, capacity), np.inf)
        self._hops = np.full((capacity, capacity), np.inf)
        self._next = np.full((capacity, capacity), -1, dtype=np.int64)
        self.add_node(start_vp)

    # ---- structure ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.nodes)

    def __contains__(self, vp: str) -> bool:
        return vp in self.index

    @property
    def dist(self) -> np.ndarray:
        """[N, N] partial-graph shortest-path metres (inf where not connected yet)."""
        n = len(self.nodes)
        return self._dist[:n, :n]

    @property
    def hops(self) -> np.ndarray:
        """[N, N] edge count of those shortest paths."""
        n = len(self.nodes)
        return self._hops[:n, :n]

    def visited(self, vp: str) -> bool:
        return self.step_ids[self.index[vp]] > 0

    def visited_nodes(self) -> list[str]:
        return [vp for vp, s in zip(self.nodes, self.step_ids) if s > 0]

    def unvisited_nodes(self) -> list[str]:
        return [vp for vp, s in zip(self.nodes, self.step_ids) if s == 0]

    def add_node(self, vp: str) -> int:
        """Index of ``vp``, adding it (unconnected) when new."""
        i = self.index.get(vp)
        if i is not None:
            return i
        i = len(self.nodes)
        if i == self._cap:
            self._grow()
        self.nodes.append(vp)
        self.index[vp] = i
        self.step_ids.append(0)
        self.sources.append([])
        self._dist[i, i] = 0.0
        self._hops[i, i] = 0.0
        self._next[i, i] = i
        return i

    def _grow(self) -> None:
        cap = self._cap * 2
        for name, fill in (("_dist", np.inf), ("_hops", np.inf), ("_next", -1)):
            old = getattr(self, name)
            new = np.full((cap, cap), fill, dtype=old.dtype)
            new[: self._cap, : self._cap] = old
            setattr(self, name, new)
        self._cap = cap

    def add_edge(self, a: str, b: str, w: float) -> None:
        """Observe the edge a--b of length ``w`` metres and update all shortest paths."""
        new_leaf = b not in self.index
        i, j = self.add_node(a), self.add_node(b)
        if i == j or not w < self._dist[i, j]:
            return  # an edge no shorter than the known path improves nothing
        n = len(self.nodes)
        if new_leaf:  # b's one edge: only the paths to and from b are new, and they all run through a
            self._dist[:n, j], self._dist[j, :n] = self._dist[:n, i] + w, self._dist[i, :n] + w
            self._hops[:n, j], self._hops[j, :n] = self._hops[:n, i] + 1, self._hops[i, :n] + 1
            self._next[:n, j] = self._next[:n, i]
            self._next[i, j] = j
            self._next[j, :n] = i
            self._dist[j, j] = self._hops[j, j] = 0.0
            self._next[j, j] = j
            return
        d, h, nx = self._dist[:n, :n], self._hops[:n, :n], self._next[:n, :n]
        rows = np.arange(n)
        via_ij = d[:, i, None] + w + d[None, j, :]  # x .. i - j .. y
        via_ji = d[:, j, None] + w + d[None, i, :]  # x .. j - i .. y
        hop_ij = h[:, i, None] + 1 + h[None, j, :]
        hop_ji = h[:, j, None] + 1 + h[None, i, :]
        first_ij = np.where(rows == i, j, nx[:, i])[:, None]  # first hop of x .. i - j
        first_ji = np.where(rows == j, i, nx[:, j])[:, None]
        use_ij = via_ij < d
        use_ji = (via_ji < d) & (via_ji < via_ij)
        use_ij &= ~use_ji
        d[...] = np.where(use_ij, via_ij, np.where(use_ji, via_ji, d))
        h[...] = np.where(use_ij, hop_ij, np.where(use_ji, hop_ji, h))
        nx[...] = np.where(
            use_ij, np.broadcast_to(first_ij, (n, n)), np.where(use_ji, np.broadcast_to(first_ji, (n, n)), nx)
        )

    def path(self, a: str, b: str) -> list[str]:
        """Viewpoints of the partial-graph shortest path a -> b, excluding a, including b."""
        i, j = self.index[a], self.index[b]
        if not math.isfinite(self._dist[i, j]):
            raise ValueError(f"{b} is not connected to {a} in the partial graph")
        out = []
        while i != j:
            i = int(self._next[i, j])
            out.append(self.nodes[i])
        return out

    def distance(self, a: str, b: str) -> float:
        return float(self._dist[self.index[a], self.index[b]])

    # ---- per-step update ---------------------------------------------------------------------
    def visit(self, vp: str, t: int, candidates, mean_slot: int, cand_slots) -> None:
        """Record the observation at step ``t`` (0-based) of the visit of ``vp``.

        Args:
            candidates: the navigable neighbours, each with ``.viewpoint`` and ``.distance`` (metres).
            mean_slot: slot id of the panorama mean of this step (the node's embedding from now on).
            cand_slots: slot id of each candidate's token, in ``candidates`` order.
        """
        i = self.add_node(vp)
        self.visit_order.append(vp)
        self.step_ids[i] = t + 1
        self.sources[i] = [mean_slot]
        for cand, slot in zip(candidates, cand_slots):
            self.add_edge(vp, cand.viewpoint, float(cand.distance))
            k = self.index[cand.viewpoint]
            if self.step_ids[k] == 0:
                self.sources[k].append(slot)

    def record_stop(self, vp: str, prob: float) -> None:
        self.stop_probs[vp] = float(prob)

    def best_stop_node(self) -> str | None:
        """The visited node with the highest recorded STOP probability (first one on ties)."""
        if not self.stop_probs:
            return None
        return max(self.stop_probs.items(), key=lambda kv: kv[1])[0]

    def position_features(self, cur_vp: str, heading: float, elevation: float) -> np.ndarray:
        """[N, 7] float32 per node, relative to the agent at ``cur_vp`` facing (heading, elevation):
        ``[sin, cos of rel heading, sin, cos of rel elevation, euclid/30, graph dist/30, hops/10]``."""
        pos = self.graph.positions[[self.graph.idx(v) for v in self.nodes]]  # [N, 3]
        c = self.index[cur_vp]
        d = pos - pos[c]
        xy = np.hypot(d[:, 0], d[:, 1])
        rel_h = np.arctan2(d[:, 0], d[:, 1]) - heading  # MatterSim: clockwise from +y
        rel_e = np.arctan2(d[:, 2], xy) - elevation
        out = np.empty((len(self.nodes), POS_DIM), dtype=np.float32)
        out[:, :4] = angle_features(rel_h, rel_e)
        out[:, 4] = np.linalg.norm(d, axis=1) / MAX_DIST
        out[:, 5] = self._dist[c, : len(self.nodes)] / MAX_DIST
        out[:, 6] = self._hops[c, : len(self.nodes)] / MAX_HOPS
        return out


@dataclass
class GraphBatch:
    """Padded tensors of B graph maps as the sequence ``[STOP] + nodes`` (S = 1 + N_max).

    Attributes:
        node_sources: [B, N, K] long slot ids of each node's sources (0 where padding).
        node_weights: [B, N, K] float weights (1/count; 0 where padding): node_img = sum_k w * bank[src].
        step_ids: [B, S] long, 0 for STOP, unvisited and padding, t+1 for visited nodes.
        pos_feats: [B, S, 7] float position features (zeros for STOP and padding).
        mask: [B, S] bool, True for STOP and real nodes.
        visited: [B, S] bool, True for visited nodes (never STOP).
        pair_dists: [B, S, S] float partial-graph metres between nodes (0 on STOP row/column, padding).
        vpids: per item, ``[None] + nodes`` (index 0 = STOP).
    """

    node_sources: torch.Tensor
    node_weights: torch.Tensor
    step_ids: torch.Tensor
    pos_feats: torch.Tensor
    mask: torch.Tensor
    visited: torch.Tensor
    pair_dists: torch.Tensor
    vpids: list[list[str | None]]

    @property
    def action_mask(self) -> torch.Tensor:
        """[B, S] bool: the allowed actions (STOP and unvisited nodes)."""
        return self.mask & ~self.visited

    def to(self, device) -> GraphBatch:
        return GraphBatch(
            *(
                getattr(self, f).to(device)
                for f in ("node_sources", "node_weights", "step_ids", "pos_feats", "mask", "visited", "pair_dists")
            ),
            vpids=self.vpids,
        )


def collate_graph_maps(
    gmaps: list[GraphMap], current: list[str], headings: list[float], elevations: list[float]
) -> GraphBatch:
    """Batch B maps seen from the agents' current poses into a :class:`GraphBatch`."""
    b = len(gmaps)
    n = max(len(g) for g in gmaps)
    k = max(1, max(len(s) for g in gmaps for s in g.sources))
    src = np.zeros((b, n, k), dtype=np.int64)
    wts = np.zeros((b, n, k), dtype=np.float32)
    steps = np.zeros((b, 1 + n), dtype=np.int64)
    pos = np.zeros((b, 1 + n, POS_DIM), dtype=np.float32)
    mask = np.zeros((b, 1 + n), dtype=bool)
    visited = np.zeros((b, 1 + n), dtype=bool)
    dists = np.zeros((b, 1 + n, 1 + n), dtype=np.float32)
    vpids = []
    for r, (g, vp, h, e) in enumerate(zip(gmaps, current, headings, elevations)):
        m = len(g)
        for i, s in enumerate(g.sources):
            if s:
                src[r, i, : len(s)] = s
                wts[r, i, : len(s)] = 1.0 / len(s)
        steps[r, 1 : 1 + m] = g.step_ids
        pos[r, 1 : 1 + m] = g.position_features(vp, h, e)
        mask[r, : 1 + m] = True
        visited[r, 1 : 1 + m] = np.asarray(g.step_ids) > 0
        dists[r, 1 : 1 + m, 1 : 1 + m] = g.dist
        vpids.append([None] + g.nodes)
    return GraphBatch(
        node_sources=torch.from_numpy(src),
        node_weights=torch.from_numpy(wts),
        step_ids=torch.from_numpy(steps),
        pos_feats=torch.from_numpy(pos),
        mask=torch.from_numpy(mask),
        visited=torch.from_numpy(visited),
        pair_dists=torch.from_numpy(dists),
        vpids=vpids,
    )
