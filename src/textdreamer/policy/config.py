"""Policy model (section ``policy``) and trainer (section ``train``) config."""
from dataclasses import dataclass


@dataclass
class PolicyConfig:
    hidden_size: int = 256  # width of node/text tokens


@dataclass
class TrainConfig:
    seed: int = 0  # global seed
