"""Embedded LM pretraining (section ``lm``) and brain training (section ``brain``) config."""
from dataclasses import dataclass


@dataclass
class LMConfig:
    d_model: int = 128  # T5 width


@dataclass
class BrainConfig:
    num_query_tokens: int = 8  # learnable Q-Former queries
