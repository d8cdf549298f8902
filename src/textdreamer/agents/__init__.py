"""Agents that run through the environment: reference agents (shortest, random, greedy) and trained policies."""

from .base import Agent, agent_names, make_agent, register_agent, run_agent

__all__ = ["Agent", "agent_names", "make_agent", "register_agent", "run_agent"]
