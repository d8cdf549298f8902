"""Agents that run through the environment: reference agents (shortest, random, greedy) and trained policies."""

from .base import Agent, run_agent
from .registry import agent_names, make_agent, register_agent

__all__ = ["Agent", "agent_names", "make_agent", "register_agent", "run_agent"]
