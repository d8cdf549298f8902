"""The agent interface and :func:`run_agent` (batches episodes through the env).

Agents are named in :mod:`textdreamer.agents.registry` (``@register_agent``, ``make_agent``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

from tqdm import tqdm

from ..data.annotations import Episode
from ..data.root import DatasetRoot
from ..env.graph_env import NavBatchEnv
from ..errors import ConfigError

Trajectory = list[tuple[str, float, float]]  # [(viewpoint, heading, elevation), ...]


class Agent(ABC):
    """Something that drives a :class:`NavBatchEnv` batch to the end.

    Attributes read by :func:`run_agent` to build the env: ``max_steps`` (moves per episode, None
    for no limit) and ``features`` (a view-feature source or None).
    """

    name: str = "agent"
    max_steps: int | None = 15
    features = None

    def check_episodes(self, episodes: Sequence[Episode]) -> None:
        """Raise ConfigError when the agent cannot run these episodes (called before any rollout).

        The default accepts every episode; agents with inputs to check override it.
        """
        return None

    @abstractmethod
    def rollout(self, env: NavBatchEnv, episodes: Sequence[Episode]) -> dict[str, Trajectory]:
        """Run ``episodes`` as one batch in ``env``; ``{instr_id: [(vp, heading, elevation), ...]}``."""


def run_agent(
    agent: Agent,
    root: DatasetRoot,
    episodes: Sequence[Episode],
    batch_size: int = 64,
    progress: bool = True,
    desc: str | None = None,
) -> dict[str, Trajectory]:
    """Run all ``episodes`` through ``agent`` in batches of ``batch_size`` (tqdm progress bar).

    Returns ``{instr_id: trajectory}`` in episode order.
    """
    if batch_size < 1:
        raise ConfigError(f"batch size must be >= 1, got {batch_size}")
    agent.check_episodes(episodes)
    env = NavBatchEnv(root, features=agent.features, max_steps=agent.max_steps)
    out: dict[str, Trajectory] = {}
    with tqdm(
        total=len(episodes), desc=desc or f"eval {agent.name}", unit="ep", disable=not progress, leave=False
    ) as bar:
        for s in range(0, len(episodes), batch_size):
            batch = episodes[s : s + batch_size]
            out.update(agent.rollout(env, batch))
            bar.update(len(batch))
    return out
