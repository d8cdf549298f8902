"""Plots (PNG, matplotlib): houses, trajectories, attention maps, curves."""
