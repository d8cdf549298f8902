"""A trained brain directory (``brain train --out``) read back frozen: :func:`load_brain`.

The directory's layout is written by :mod:`textdreamer.train.brain_trainer`; ``state.json`` names the
LM (path + fingerprint), the config, the feature width and the best weights file. An LM path relative
to the brain directory that holds a checkpoint there is read from there (a saved agent's brains).
"""

from __future__ import annotations

from pathlib import Path

from safetensors.torch import load_file

from ..brain_config import BrainConfig
from ..data.jsonio import read_json
from ..errors import DataError
from .backbone import load_backbone
from .brain import Brain, make_brain

STATE = "state.json"


def lm_path(brain_dir: str | Path, meta: dict) -> Path:
    """The LM directory of a brain's ``state.json`` ``meta``: relative to ``brain_dir`` where it holds a
    checkpoint there (a saved agent's brains), else the recorded path as it is."""
    inside = Path(brain_dir) / meta["lm"]
    return inside if (inside / "config.json").is_file() else Path(meta["lm"])


def load_brain(brain_dir: str | Path, lm_dir: str | Path | None = None) -> tuple[Brain, dict]:
    """The best weights of a trained brain on its frozen LM (checked against the recorded fingerprint)."""
    brain_dir = Path(brain_dir)
    meta = read_json(brain_dir / STATE)
    if not meta.get("best"):
        raise DataError(brain_dir / STATE, "best", "no validated checkpoint yet")
    backbone = load_backbone(lm_dir or lm_path(brain_dir, meta))
    if backbone.fingerprint != meta["lm_fingerprint"]:
        raise DataError(
            brain_dir / STATE, "lm_fingerprint", f"the LM at {backbone.path} is not the one this brain was trained on"
        )
    cfg = BrainConfig(**meta["config"])
    brain = make_brain(meta["kind"], backbone, cfg, meta["feature_dim"])
    brain.load_trainable_state_dict(load_file(str(brain_dir / meta["best"]["file"])))
    brain.eval()
    brain.digest = meta["best"]["digest"]
    return brain, meta
