"""Batched graph environment (no MatterSim): observations, stepping, teacher and pseudo-demonstrator."""
