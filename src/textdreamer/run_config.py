"""``textdreamer run`` config (section ``run``): the pipeline's budget on top of the other sections.

The sections ``lm``, ``brain``, ``policy`` and ``train`` of the same preset size each stage; ``run``
only says how the pipeline chains them: how many stages run side by side, what the brains cache ahead,
which reports it writes. The budgets ``make run`` (preset ``cpu``) cuts to stay within minutes on 2
cores are those sections' own keys (``lm.steps``, ``brain.steps``, ``train.iterations``,
``train.val_every``), set in ``configs/run/{preset}.yaml`` (see textdreamer.config).
"""

from dataclasses import dataclass, field

from .errors import ConfigError

ZERO_SHOT_DATASETS = ("REVERIE", "R4R")


@dataclass
class RunConfig:
    jobs: int = 2  # independent stages run side by side as processes (the two brains; baseline and ATD)
    cache_hops: int = 1  # brain states are cached ahead for viewpoints within this many hops of each path
    cache_path_headings: bool = False  # cache ahead only the paths' own (viewpoint, heading) pairs (the rest on demand)
    cache_splits: list[str] = field(default_factory=lambda: ["train", "val_seen", "val_unseen"])  # splits cached ahead
    fine_tune: int = 0  # 0: baseline and ATD trained side by side from scratch; N: the baseline trains beside the LM pretraining, then baseline and ATD each fine-tune it N iterations side by side (the rows compared)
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
        for key in ("cache_hops", "r4r_paths", "fine_tune"):
            if getattr(self, key) < 0:
                raise ConfigError(f"config key run.{key}: must be >= 0, got {getattr(self, key)}")
        return self
