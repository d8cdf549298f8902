"""Batched navigation environment on the connectivity graphs (no MatterSim; as DUET's ``env.py``).

An agent stands at a viewpoint with a heading and elevation. Each step it either moves to a
navigable neighbour (an edge of the scan graph) or stops. After a move it faces the direction of
that move with elevation 0, as DUET (``heading_elevation(prev, new)``), unless the agent gives its
own heading (MatterSim agents that keep the camera heading, e.g. the R2R random baseline).

Per (scan, viewpoint) the static candidate data (neighbour ids, absolute directions, candidate views,
edge lengths) is computed once and cached in a :class:`NeighbourTable`; each observation only adds
the angles relative to the agent's current heading.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..data.annotations import Episode
from ..data.connectivity import VIEW_ELEVATIONS, VIEW_HEADINGS, angle_features, nearest_view
from ..data.root import DatasetRoot
from ..errors import TextdreamerError

TWO_PI = 2 * math.pi


class InvalidAction(TextdreamerError, ValueError):
    """An agent asked for a move the environment cannot make (a bug in the agent)."""


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + math.pi) % TWO_PI - math.pi


@dataclass(frozen=True)
class NeighbourTable:
    """Static navigable neighbours of one viewpoint (K of them, sorted by viewpoint id).

    Attributes:
        viewpoints: the K neighbour ids.
        view_index: [K] int, the candidate view (0..35) of each neighbour (``graph.candidate_view``).
        heading: [K] absolute MatterSim heading towards each neighbour, radians in [0, 2pi).
        elevation: [K] elevation towards each neighbour, radians.
        distance: [K] Euclidean edge length in metres.
    """

    viewpoints: tuple[str, ...]
    view_index: np.ndarray
    heading: np.ndarray
    elevation: np.ndarray
    distance: np.ndarray


@dataclass(frozen=True, slots=True)
class Candidate:
    """A navigable neighbour as seen from the agent's pose (angles relative to the agent)."""

    viewpoint: str  # neighbour viewpoint id
    view_index: int  # candidate view 0..35 whose centre is closest to the neighbour's direction
    heading: float  # absolute heading towards the neighbour (radians, [0, 2pi))
    elevation: float  # absolute elevation towards the neighbour (radians)
    rel_heading: float  # heading relative to the agent's heading, [-pi, pi)
    rel_elevation: float  # elevation relative to the agent's elevation
    distance: float  # edge length in metres


@dataclass(slots=True)
class Observation:
    """What an agent sees at one step of one episode.

    ``view_feats`` is [36, D] (None without a feature source); ``angle_feats`` is [36, 4]
    ``[sin h, cos h, sin e, cos e]`` of the 36 views relative to the agent's heading and elevation.
    """

    instr_id: str
    scan: str
    viewpoint: str
    heading: float  # radians, [0, 2pi)
    elevation: float  # radians
    t: int  # moves made so far
    instruction: str
    episode: Episode
    view_feats: np.ndarray | None
    angle_feats: np.ndarray
    candidates: list[Candidate]
    done: bool


class NavBatchEnv:
    """A batch of episodes stepping on the scan graphs.

    Args:
        root: the dataset root (graphs come from ``root.graph``, cached there).
        features: optional feature source with ``get(scan, vp) -> np.ndarray [36, D]``; None gives
            observations without view features.
        max_steps: moves after which an item ends where it stands (None: no limit).
    """

    def __init__(self, root: DatasetRoot, features=None, max_steps: int | None = 15):
        if max_steps is not None and max_steps < 0:
            raise ValueError(f"max_steps must be >= 0 or None, got {max_steps}")
        self.root, self.features, self.max_steps = root, features, max_steps
        self._tables: dict[tuple[str, str], NeighbourTable] = {}
        self._angle_cache: dict[tuple[float, float], np.ndarray] = {}
        self.episodes: list[Episode] = []
        self.trajectories: dict[str, list[tuple[str, float, float]]] = {}
        self.paths: dict[str, list[str]] = {}
        self._obs: list[Observation] = []

    # ---- static graph data --------------------------------------------------------------------
    def neighbours(self, scan: str, vp: str) -> NeighbourTable:
        """The cached :class:`NeighbourTable` of ``vp`` in ``scan``."""
        key = (scan, vp)
        tab = self._tables.get(key)
        if tab is None:
            g = self.root.graph(scan)
            i = g.idx(vp)
            nbrs = sorted(g.neighbors[i], key=lambda j: g.viewpoints[j])
            d = g.positions[nbrs] - g.positions[i] if nbrs else np.zeros((0, 3))  # [K, 3]
            heading = np.arctan2(d[:, 0], d[:, 1]) % TWO_PI
            elevation = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
            tab = NeighbourTable(
                viewpoints=tuple(g.viewpoints[j] for j in nbrs),
                view_index=np.array([nearest_view(h, e) for h, e in zip(heading, elevation)], dtype=np.int64),
                heading=heading,
                elevation=elevation,
                distance=np.linalg.norm(d, axis=1),
            )
            self._tables[key] = tab
        return tab

    def angle_feats(self, heading: float, elevation: float) -> np.ndarray:
        """[36, 4] float32 angle features of the 36 views relative to (heading, elevation), cached."""
        key = (round(heading, 9), round(elevation, 9))
        a = self._angle_cache.get(key)
        if a is None:
            if len(self._angle_cache) > 20_000:  # bounded: headings are continuous
                self._angle_cache.clear()
            a = angle_features(VIEW_HEADINGS - heading, VIEW_ELEVATIONS - elevation).astype(np.float32)
            a.setflags(write=False)
            self._angle_cache[key] = a
        return a

    # ---- episodes -----------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return len(self.episodes)

    def _observe(self, k: int, vp: str, heading: float, elevation: float, t: int, done: bool) -> Observation:
        ep = self.episodes[k]
        tab = self.neighbours(ep.scan, vp)
        rel_h = wrap_angle(tab.heading - heading)
        rel_e = tab.elevation - elevation
        cands = [
            Candidate(v, int(ix), float(h), float(e), float(rh), float(re), float(d))
            for v, ix, h, e, rh, re, d in zip(
                tab.viewpoints, tab.view_index, tab.heading, tab.elevation, rel_h, rel_e, tab.distance
            )
        ]
        feats = self.features.get(ep.scan, vp) if self.features is not None else None
        return Observation(
            instr_id=ep.instr_id,
            scan=ep.scan,
            viewpoint=vp,
            heading=heading,
            elevation=elevation,
            t=t,
            instruction=ep.instruction,
            episode=ep,
            view_feats=feats,
            angle_feats=self.angle_feats(heading, elevation),
            candidates=cands,
            done=done,
        )

    def reset(self, episodes: Sequence[Episode]) -> list[Observation]:
        """Start a batch at each episode's start viewpoint and heading (elevation 0)."""
        ids = [ep.instr_id for ep in episodes]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise InvalidAction(f"reset: instr_id {dup} appears twice in one batch")
        self.episodes = list(episodes)
        self.trajectories, self.paths, self._obs = {}, {}, []
        for k, ep in enumerate(self.episodes):
            g = self.root.graph(ep.scan)
            if ep.start not in g:
                raise InvalidAction(
                    f"reset: instr_id {ep.instr_id}: start {ep.start} is not a viewpoint of scan {ep.scan}"
                )
            heading = float(ep.heading) % TWO_PI
            self.trajectories[ep.instr_id] = [(ep.start, heading, 0.0)]
            self.paths[ep.instr_id] = [ep.start]
            self._obs.append(self._observe(k, ep.start, heading, 0.0, 0, done=self.max_steps == 0))
        return list(self._obs)

    def step(
        self,
        actions: Sequence[str | None],
        headings: Sequence[float | None] | None = None,
        wait: Sequence[bool] | None = None,
    ) -> list[Observation]:
        """Apply one action per item: a neighbouring viewpoint id to move to, or None to STOP.

        Ended items ignore their action. ``headings`` optionally gives, per item, the heading to face
        after its move (None: face the direction of the move, as DUET); elevation is 0 after a move.
        An item ends on STOP or when it has made ``max_steps`` moves. Items with ``wait[k]`` true keep
        their pose and ignore their action (they wait while others move, e.g. along a graph policy's
        multi-hop path). Returns the new observations.
        """
        if len(actions) != len(self._obs):
            raise InvalidAction(f"step: got {len(actions)} actions for a batch of {len(self._obs)}")
        if headings is not None and len(headings) != len(self._obs):
            raise InvalidAction(f"step: got {len(headings)} headings for a batch of {len(self._obs)}")
        if wait is not None and len(wait) != len(self._obs):
            raise InvalidAction(f"step: got {len(wait)} wait flags for a batch of {len(self._obs)}")
        for k, (ob, act) in enumerate(zip(self._obs, actions)):
            if ob.done or (wait is not None and wait[k]):
                continue
            if act is None:
                self._obs[k] = self._observe(k, ob.viewpoint, ob.heading, ob.elevation, ob.t, done=True)
                continue
            tab = self.neighbours(ob.scan, ob.viewpoint)
            try:
                j = tab.viewpoints.index(act)
            except ValueError:
                raise InvalidAction(
                    f"step: instr_id {ob.instr_id}: {act!r} is not a navigable neighbour of "
                    f"{ob.viewpoint} in scan {ob.scan} (neighbours: {', '.join(tab.viewpoints) or 'none'})"
                ) from None
            h = headings[k] if headings is not None else None
            heading = float(tab.heading[j]) if h is None else float(h) % TWO_PI
            t = ob.t + 1
            self.trajectories[ob.instr_id].append((act, heading, 0.0))
            self.paths[ob.instr_id].append(act)
            done = self.max_steps is not None and t >= self.max_steps
            self._obs[k] = self._observe(k, act, heading, 0.0, t, done=done)
        return list(self._obs)

    @property
    def observations(self) -> list[Observation]:
        """The current observations (as last returned by reset/step)."""
        return list(self._obs)

    @property
    def all_done(self) -> bool:
        return all(ob.done for ob in self._obs)
