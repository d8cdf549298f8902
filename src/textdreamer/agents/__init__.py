"""Agents that run through the environment: reference agents (shortest, random, greedy) and trained policies."""
