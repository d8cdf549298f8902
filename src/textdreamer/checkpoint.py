"""Checkpoints without pickles: safetensors for tensors, JSON for everything else.

A checkpoint is a directory written whole under a temporary name and renamed into place (atomic on
one filesystem), so a killed run leaves either the old or the new checkpoint, never half of one::

    model.safetensors       the model's state_dict
    meta.json               what is needed to rebuild the model (configs, feature/text widths, ...)
    optimizer.safetensors   optimizer state tensors, keys "{param_index}.{name}"   (resumable only)
    state.json              optimizer param groups and scalar state, scheduler, RNG states
                            (torch / numpy / python, as JSON lists), iteration and trainer state

Loading uses ``safetensors.torch.load_file`` and ``json`` only; ``torch.load`` is never called.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import uuid
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from .data.jsonio import read_json, write_json_atomic
from .errors import DataError

MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optimizer.safetensors"
META_FILE = "meta.json"
STATE_FILE = "state.json"
FORMAT = 1


# ---- RNG --------------------------------------------------------------------------------------
def rng_state() -> dict:
    """torch, numpy (legacy global) and python RNG states as JSON-serialisable values."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state().tolist(),
        "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
        "python": [version, list(internal), gauss_next],
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))


def seed_everything(seed: int) -> None:
    """Seed torch, numpy's global RNG and python's ``random``."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


# ---- optimizer ----------------------------------------------------------------------------------
def _split_optimizer(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = optimizer.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{pid}.{name}"] = v.detach().contiguous().cpu()
            else:
                scalars.setdefault(str(pid), {})[name] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _join_optimizer(tensors: dict[str, torch.Tensor], js: dict) -> dict:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    for pid, st in js.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(st)
    groups = []
    for g in js["param_groups"]:
        g = dict(g)
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


# ---- directories --------------------------------------------------------------------------------
def _model_tensors(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}


def write_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    meta: dict,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler=None,
    state: dict | None = None,
) -> Path:
    """Write a checkpoint directory atomically (temp dir + rename); returns ``path``.

    Without ``optimizer`` only the weights and ``meta`` are written (an inference checkpoint).
    ``state`` holds JSON-serialisable trainer state; RNG states are added automatically.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        save_file(_model_tensors(model), str(tmp / MODEL_FILE))
        (tmp / META_FILE).write_text(json.dumps({"format": FORMAT, **meta}, indent=1, sort_keys=True))
        if optimizer is not None:
            tensors, opt_js = _split_optimizer(optimizer)
            save_file(tensors, str(tmp / OPTIM_FILE))
            full = {
                "optimizer": opt_js,
                "scheduler": scheduler.state_dict() if scheduler is not None else None,
                "rng": rng_state(),
                "trainer": state or {},
            }
            (tmp / STATE_FILE).write_text(json.dumps(full))
        for f in tmp.iterdir():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def is_checkpoint(path: str | Path) -> bool:
    path = Path(path)
    return (path / MODEL_FILE).is_file() and (path / META_FILE).is_file()


def read_meta(path: str | Path) -> dict:
    """The checkpoint's ``meta.json``."""
    f = Path(path) / META_FILE
    if not f.is_file():
        raise DataError(f, None, "not a checkpoint (meta.json missing)")
    meta = read_json(f)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataError(f, "format", f"unsupported checkpoint format (expected {FORMAT})")
    return meta


def load_weights(path: str | Path, model: torch.nn.Module) -> None:
    """Load ``model.safetensors`` into ``model`` (strict); DataError on missing or mismatched keys."""
    f = Path(path) / MODEL_FILE
    if not f.is_file():
        raise DataError(f, None, "checkpoint weights not found")
    try:
        model.load_state_dict(load_file(str(f)), strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        raise DataError(f, None, f"weights do not fit the model: {' '.join(first[:2])[:300]}") from None


def load_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler=None,
    restore_rng: bool = True,
) -> dict:
    """Load weights (and optimizer, scheduler, RNG when given/asked); returns the trainer state dict."""
    path = Path(path)
    load_weights(path, model)
    if optimizer is None and scheduler is None and not restore_rng:
        return {}
    sf = path / STATE_FILE
    if not sf.is_file():
        raise DataError(sf, None, "not a resumable checkpoint (state.json missing)")
    full = read_json(sf)
    if optimizer is not None:
        optimizer.load_state_dict(_join_optimizer(load_file(str(path / OPTIM_FILE)), full["optimizer"]))
    if scheduler is not None and full.get("scheduler") is not None:
        scheduler.load_state_dict(full["scheduler"])
    if restore_rng:
        set_rng_state(full["rng"])
    return full.get("trainer", {})


# ---- the run's pointer file -----------------------------------------------------------------------
POINTER = "checkpoints.json"


def read_pointer(run_dir: str | Path) -> dict:
    """``{"last": rel path | None, "best": rel path | None, ...}`` of a run directory ({} when absent)."""
    f = Path(run_dir) / POINTER
    return read_json(f) if f.is_file() else {}


def write_pointer(run_dir: str | Path, pointer: dict) -> None:
    """Atomically replace the pointer file, then delete checkpoint dirs it no longer names."""
    run_dir = Path(run_dir)
    write_json_atomic(run_dir / POINTER, pointer)
    keep = {v for k, v in pointer.items() if k in ("last", "best") and v}
    ck = run_dir / "ckpt"
    if ck.is_dir():
        for d in ck.iterdir():
            if d.is_dir() and f"ckpt/{d.name}" not in keep:
                shutil.rmtree(d, ignore_errors=True)
