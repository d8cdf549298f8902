"""A trained brain directory (``brain train --out``) read back frozen: :func:`load_brain`.

The directory's layout is written by :mod:`textdreamer.train.brain_trainer`; ``state.json`` names the
LM (path + fingerprint), the config, the feature width and the best weights (``best["file"]``: a
checkpoint's ``model.safetensors`` under ``ckpt/best_N/``, or the flat ``best.safetensors`` of
directories written before). An LM path relative to the brain directory that holds a checkpoint there
is read from there (a saved agent's brains).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from ..brain_config import BrainConfig
from ..checkpoint import MODEL_FILE, read_checkpoint, read_tensors
from ..data.jsonio import read_json
from ..errors import DataError
from .backbone import load_backbone
from .brain import Brain, make_brain
from .llm_sources import is_source, source_dir

STATE = "state.json"


def lm_path(brain_dir: str | Path, meta: dict) -> Path:
    """The LM directory of a brain's ``state.json`` ``meta``: relative to ``brain_dir`` where it holds a
    checkpoint there (a saved agent's brains), else the recorded path as it is; resolved, so that one LM
    has one spelling wherever its brains lie (its encoder and fingerprint are shared by path). A packaged LLM's
    name (``smollm2``) is its converted directory, made from the package where it is not yet."""
    if is_source(meta["lm"]):
        return source_dir(meta["lm"]).resolve()
    inside = Path(brain_dir) / meta["lm"]
    return (inside if (inside / "config.json").is_file() else Path(meta["lm"])).resolve()


def brain_digest(weights_file: Path, lm_fingerprint: str, kind: str) -> str:
    """Short hash identifying a trained brain: its weights, its LM and its kind (the cache key)."""
    h = hashlib.sha256(weights_file.read_bytes())
    h.update(f"{lm_fingerprint}:{kind}".encode())
    return h.hexdigest()[:16]


def load_trainable(brain: Brain, tensors: dict[str, torch.Tensor], f: Path) -> None:
    """Load a brain's trainable weights; a foreign file ``f`` is a one-line DataError."""
    try:
        brain.load_trainable_state_dict(tensors)
    except ValueError as e:
        raise DataError(f, None, str(e)) from None


def load_brain(brain_dir: str | Path, lm_dir: str | Path | None = None) -> tuple[Brain, dict]:
    """The best weights of a trained brain on its frozen LM (checked against the recorded fingerprint
    and the best weights' digest)."""
    brain_dir = Path(brain_dir)
    meta = read_json(brain_dir / STATE)
    if not isinstance(meta, dict):
        raise DataError(brain_dir / STATE, None, "expected a JSON object")
    for key in ("kind", "lm", "lm_fingerprint", "config", "feature_dim"):
        if key not in meta:
            raise DataError(brain_dir / STATE, key, "missing")
    if not meta.get("best"):
        raise DataError(brain_dir / STATE, "best", "no validated checkpoint yet")
    if not isinstance(meta["best"], dict) or not isinstance(meta["best"].get("file"), str):
        raise DataError(brain_dir / STATE, "best.file", "missing or not a path")
    backbone = load_backbone(lm_dir or lm_path(brain_dir, meta))
    if backbone.fingerprint != meta["lm_fingerprint"]:
        raise DataError(
            brain_dir / STATE, "lm_fingerprint", f"the LM at {backbone.path} is not the one this brain was trained on"
        )
    cfg = BrainConfig(**meta["config"])
    brain = make_brain(meta["kind"], backbone, cfg, meta["feature_dim"])
    best = brain_dir / meta["best"]["file"]
    tensors = read_checkpoint(best.parent).weights if best.name == MODEL_FILE else read_tensors(best)
    if brain_digest(best, meta["lm_fingerprint"], meta["kind"]) != meta["best"].get("digest"):
        raise DataError(best, None, f"damaged file (its digest differs from best.digest in {brain_dir / STATE})")
    load_trainable(brain, tensors, best)
    brain.eval()
    brain.digest = meta["best"]["digest"]
    return brain, meta
