"""``textdreamer run`` config (section ``run``): the pipeline's budget on top of the other sections.

The sections ``lm``, ``brain``, ``policy`` and ``train`` of the same preset size each stage; ``run``
only says how the pipeline chains them: how many stages run side by side and which step counts it
cuts so that ``make run`` (preset ``cpu``) stays within minutes on 2 cores. 0 keeps the preset's value.
"""

from dataclasses import dataclass, field

from .errors import ConfigError

ZERO_SHOT_DATASETS = ("REVERIE", "R4R")


@dataclass
class RunConfig:
    jobs: int = 2  # independent stages run side by side as processes (the two brains; baseline and ATD)
    lm_steps: int = 0  # lm.steps of the LM pretrain stage (0: the lm preset's)
    brain_steps: int = 0  # brain.steps of each brain (0: the brain preset's)
    policy_iterations: int = 0  # train.iterations of the baseline and ATD policies (0: the train preset's)
    policy_val_points: int = 0  # validations during policy training: train.val_every = policy_iterations // this (0: the train preset's val_every)
    cache_hops: int = 1  # brain states are cached ahead for viewpoints within this many hops of each path
    cache_path_headings: bool = False  # cache ahead only the paths' own (viewpoint, heading) pairs (the rest on demand)
    cache_splits: list[str] = field(default_factory=lambda: ["train", "val_seen", "val_unseen"])  # splits cached ahead
    figures: bool = True  # write the curves, SGCA attention and episode PNGs
    zero_shot: list[str] = field(
        default_factory=lambda: ["REVERIE", "R4R"]
    )  # R2R runs: evaluated zero-shot on these val_unseen
    r4r_paths: int = 300  # R4R val_unseen paths generated for the zero-shot row (0: all joins, ~60k)

    def validate(self) -> "RunConfig":
        """Raise ConfigError (one line naming the key) on an impossible setting; return self."""
        for ds in self.zero_shot:
            if ds not in ZERO_SHOT_DATASETS:
                raise ConfigError(f"config key run.zero_shot: {ds!r} is not one of {', '.join(ZERO_SHOT_DATASETS)}")
        if self.jobs < 1:
            raise ConfigError(f"config key run.jobs: must be >= 1, got {self.jobs}")
        for key in ("lm_steps", "brain_steps", "policy_iterations", "policy_val_points", "cache_hops", "r4r_paths"):
            if getattr(self, key) < 0:
                raise ConfigError(f"config key run.{key}: must be >= 0, got {getattr(self, key)}")
        return self
