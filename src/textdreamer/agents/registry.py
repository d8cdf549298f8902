"""The agent registry: names of the reference agents, and :func:`make_agent`.

Agents register with ``@register_agent("name")``; modules holding agents are listed in
``AGENT_MODULES`` and imported on first use (a listed module that is not written yet is skipped).
A name that is an existing directory is a trained policy run, loaded by
:func:`textdreamer.agents.policy.load_policy_agent`.
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Callable
from pathlib import Path

from ..data.root import DatasetRoot
from ..errors import ConfigError
from .base import Agent
from .policy import load_policy_agent

# Modules that define agents with @register_agent (imported lazily, in this order).
AGENT_MODULES = ("textdreamer.agents.reference", "textdreamer.agents.greedy")

_REGISTRY: dict[str, Callable[..., Agent]] = {}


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
        return load_policy_agent(Path(name), root, seed=seed, **kw)
    raise ConfigError(
        f"agent {name}: not a reference agent ({', '.join(sorted(_REGISTRY))}) and not a trained run directory"
    )
