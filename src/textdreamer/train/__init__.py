"""Trainers: stage-1 brains, stage-2 policy; checkpoints and distributed helpers."""
