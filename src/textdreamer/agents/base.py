"""The agent interface, the agent registry, and :func:`run_agent` (batches episodes through the env).

Agents register with ``@register_agent("name")``; modules holding agents are listed in
``AGENT_MODULES`` and imported on first use (a listed module that is not written yet is skipped).
A name that is an existing directory is a trained policy run, loaded by
``textdreamer.policy.agent.load_policy_agent``.
"""

from __future__ import annotations

import importlib
import importlib.util
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from pathlib import Path

from tqdm import tqdm

from ..data.annotations import Episode
from ..data.root import DatasetRoot
from ..env.graph_env import NavBatchEnv
from ..errors import ConfigError

Trajectory = list[tuple[str, float, float]]  # [(viewpoint, heading, elevation), ...]

# Modules that define agents with @register_agent (imported lazily, in this order).
AGENT_MODULES = ("textdreamer.agents.reference", "textdreamer.agents.greedy")

_REGISTRY: dict[str, Callable[..., Agent]] = {}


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


def register_agent(name: str):
    """Class/function decorator: ``make_agent(name, root, seed, **kw)`` calls ``factory(root, seed=seed, **kw)``."""

    def deco(factory):
        if name in _REGISTRY and _REGISTRY[name] is not factory:
            raise ValueError(f"agent {name!r} registered twice")
        _REGISTRY[name] = factory
        return factory

    return deco


def _load_agent_modules() -> None:
    for mod in AGENT_MODULES:
        if importlib.util.find_spec(mod) is not None:
            importlib.import_module(mod)


def agent_names() -> list[str]:
    """Names of the registered reference agents."""
    _load_agent_modules()
    return sorted(_REGISTRY)


def make_agent(name: str, root: DatasetRoot | str | Path, seed: int = 0, **kw) -> Agent:
    """A registered agent by name, or a trained policy when ``name`` is an existing run directory."""
    root = root if isinstance(root, DatasetRoot) else DatasetRoot(root)
    _load_agent_modules()
    if name in _REGISTRY:
        return _REGISTRY[name](root, seed=seed, **kw)
    if Path(name).is_dir():
        if importlib.util.find_spec("textdreamer.policy.agent") is None:
            raise ConfigError(
                f"agent {name}: not a reference agent and not a trained run directory "
                "(textdreamer.policy.agent is not available)"
            )
        from ..policy.agent import load_policy_agent

        return load_policy_agent(Path(name), root, seed=seed, **kw)
    raise ConfigError(
        f"agent {name}: not a reference agent ({', '.join(sorted(_REGISTRY))}) and not a trained run directory"
    )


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
