"""Reference agents: ``shortest`` (oracle, follows the shortest path to the goal) and ``random``
(the R2R paper's random baseline, Anderson et al. 2018, ``RandomAgent`` of Matterport3DSimulator).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence

import numpy as np

from ..data.annotations import Episode
from ..data.root import DatasetRoot
from ..env.graph_env import NavBatchEnv, NeighbourTable, wrap_angle
from ..errors import ConfigError
from .base import Agent, Trajectory
from .registry import register_agent

TURN = math.pi / 6  # one discretized MatterSim heading step (30 deg)
# MatterSim's forward field of view: populateNavigable keeps neighbours with
# cos(angle to the camera axis) >= cos(vfov * width / height / 2); with the R2R camera (640x480,
# VFOV 60 deg) that is 60 * 4/3 / 2 = 40 deg. (The optical half-HFOV, atan(tan 30deg * 4/3), is 37.6 deg.)
MATTERSIM_HALF_HFOV_DEG = 60.0 * 640 / 480 / 2


@register_agent("shortest")
class ShortestAgent(Agent):
    """Oracle: follows ``graph.shortest_path(start, goal)``, then STOPs (SR/OSR/SPL 100 by construction)."""

    name = "shortest"
    max_steps = None

    def __init__(self, root: DatasetRoot, seed: int = 0):
        self.root = root

    def check_episodes(self, episodes: Sequence[Episode]) -> None:
        for ep in episodes:
            if not ep.has_goal:
                raise ConfigError(
                    f"agent shortest: instr_id {ep.instr_id} has no goal (a test split): "
                    "the shortest-path oracle needs goals"
                )

    def rollout(self, env: NavBatchEnv, episodes: Sequence[Episode]) -> dict[str, Trajectory]:
        self.check_episodes(episodes)
        plans = {ep.instr_id: self.root.graph(ep.scan).shortest_path(ep.start, ep.goal) for ep in episodes}
        obs = env.reset(episodes)
        while not all(ob.done for ob in obs):
            obs = env.step(
                [None if ob.done or ob.t + 1 >= len(plans[ob.instr_id]) else plans[ob.instr_id][ob.t + 1] for ob in obs]
            )
        return {ep.instr_id: env.trajectories[ep.instr_id] for ep in episodes}


def forward_neighbour(
    tab: NeighbourTable,
    heading: float,
    elevation: float = 0.0,
    half_hfov: float = math.radians(MATTERSIM_HALF_HFOV_DEG),
) -> int | None:
    """Index into ``tab`` of MatterSim's forward move (``navigableLocations[1]``), None if none.

    A neighbour is in view when the angle between its horizontal direction and the camera's heading
    is at most ``half_hfov`` (neighbours straight above/below have no horizontal direction and are
    never in view); among those, the one with the smallest ``hypot(rel_heading, rel_elevation)``
    (elevation relative to the camera's) is chosen, ties to the smallest viewpoint id.
    """
    if not tab.viewpoints:
        return None
    rel_h = wrap_angle(tab.heading - heading)
    horizontal = tab.distance * np.cos(tab.elevation) > 1e-9
    inside = horizontal & (np.cos(rel_h) >= math.cos(half_hfov) - 1e-12)
    if not inside.any():
        return None
    score = np.where(inside, np.hypot(rel_h, tab.elevation - elevation), np.inf)
    return int(np.argmin(score))


@register_agent("random")
class RandomAgent(Agent):
    """The R2R random baseline on the graph.

    Rule (Matterport3DSimulator ``tasks/R2R/agent.py: RandomAgent`` with MatterSim's discretized
    views): the start heading is snapped to the 30-deg grid; the agent turns right ``n ~ U{0..11}``
    times (30 deg each); then, until it has made ``max_forward`` (5) forward moves or used
    ``max_actions`` (30) actions in all (turns included), it moves forward when a neighbour is in
    view (:func:`forward_neighbour`: within ``half_hfov_deg`` of the heading, the one closest to the
    image centre) and otherwise turns right 30 deg. A forward move keeps the camera heading
    (MatterSim), so each trajectory entry records the heading after its move; in-place turns add
    no entry. Then it stops. ``n`` is drawn from a generator seeded by ``(seed, crc32(instr_id))``,
    so results do not depend on batching or order.
    """

    name = "random"

    def __init__(
        self,
        root: DatasetRoot,
        seed: int = 0,
        max_forward: int = 5,
        max_actions: int = 30,
        half_hfov_deg: float = MATTERSIM_HALF_HFOV_DEG,
    ):
        if not 0 < half_hfov_deg <= 180:
            raise ConfigError(f"agent random: half_hfov_deg must be in (0, 180], got {half_hfov_deg}")
        self.root, self.seed = root, int(seed)
        self.max_forward, self.max_actions = int(max_forward), int(max_actions)
        self.max_steps = self.max_forward
        self.half_hfov = math.radians(half_hfov_deg)

    def initial_turns(self, instr_id: str) -> int:
        """Number of right turns 0..11 for an episode (deterministic in seed and instr_id)."""
        rng = np.random.default_rng([self.seed, zlib.crc32(instr_id.encode())])
        return int(rng.integers(0, 12))

    def rollout(self, env: NavBatchEnv, episodes: Sequence[Episode]) -> dict[str, Trajectory]:
        obs = env.reset(episodes)
        state = []  # per item: [heading, actions used, forward moves]
        for ep in episodes:
            n = self.initial_turns(ep.instr_id)
            snapped = math.floor((ep.heading % (2 * math.pi)) / TURN + 0.5)
            state.append([((snapped + n) % 12) * TURN, n, 0])
        while not all(ob.done for ob in obs):
            actions, headings = [], []
            for ob, st in zip(obs, state):
                act = None
                while not ob.done and st[2] < self.max_forward and st[1] < self.max_actions:
                    tab = env.neighbours(ob.scan, ob.viewpoint)
                    j = forward_neighbour(tab, st[0], 0.0, self.half_hfov)
                    st[1] += 1
                    if j is None:
                        st[0] = (st[0] + TURN) % (2 * math.pi)
                        continue
                    act, st[2] = tab.viewpoints[j], st[2] + 1
                    break
                actions.append(act)
                headings.append(st[0])
            obs = env.step(actions, headings)
        return {ep.instr_id: env.trajectories[ep.instr_id] for ep in episodes}
