"""World generation config (section ``world``)."""
from dataclasses import dataclass


@dataclass
class WorldConfig:
    seed: int = 0  # generator seed
