"""Checkpoints without pickles: safetensors for tensors, JSON for everything else.

A checkpoint is a directory written whole under a temporary name and renamed into place (atomic on
one filesystem), so a killed run leaves either the old or the new checkpoint, never half of one::

    model.safetensors       the model's state_dict
    meta.json               what is needed to rebuild the model (configs, feature/text widths, ...)
                            and the sha256 of the other files ("sha256"; absent in older checkpoints)
    optimizer.safetensors   optimizer state tensors, keys "{param_index}.{name}"   (resumable only)
    state.json              optimizer param groups and scalar state, scheduler, RNG states
                            (torch / numpy / python, as JSON lists), iteration and trainer state

Loading uses ``safetensors.torch.load`` and ``json`` only; ``torch.load`` is never called. Every file
is read and checked (present, whole, digest) before anything is applied; a bad one is a one-line
DataError naming it (``ckpt/iter_0000200/model.safetensors: truncated or damaged safetensors file``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import random
import shutil
import sys
import uuid
from pathlib import Path

import numpy as np
import safetensors.torch
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .data.jsonio import read_json, write_json_atomic
from .errors import DataError

MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optimizer.safetensors"
META_FILE = "meta.json"
STATE_FILE = "state.json"
SUMS = "sha256"  # meta.json key: {file name: hex sha256} of the other files (absent in older checkpoints)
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


# ---- reading files -------------------------------------------------------------------------------
def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _read_bytes(f: Path) -> bytes:
    if not f.is_file():
        raise DataError(f, None, "a directory, expected a checkpoint file" if f.is_dir() else "checkpoint file missing")
    try:
        return f.read_bytes()
    except OSError as e:
        raise DataError(f, None, f"unreadable ({type(e).__name__}: {e})") from None


def _check_sum(f: Path, data: bytes, sha256: str | None) -> None:
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise DataError(f, None, f"damaged file (its sha256 differs from the one in {META_FILE})")


def _damaged(f: Path, e: Exception) -> DataError:
    msg = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
    return DataError(f, None, f"truncated or damaged safetensors file ({msg})")


def check_safetensors(file: str | Path) -> None:
    """A safetensors file's header and size, without reading its tensors (large LM weights); a
    missing, truncated or damaged file is a one-line DataError naming it."""
    f = Path(file)
    if not f.is_file():
        raise DataError(f, None, "a directory, expected a checkpoint file" if f.is_dir() else "checkpoint file missing")
    try:
        with safe_open(str(f), framework="pt"):
            pass
    except (SafetensorError, OSError) as e:
        raise _damaged(f, e) from None


def read_tensors(file: str | Path, sha256: str | None = None) -> dict[str, torch.Tensor]:
    """Every tensor of a safetensors file; one-line DataError naming it when it is missing, truncated,
    damaged, or its bytes differ from ``sha256``."""
    f = Path(file)
    data = _read_bytes(f)
    try:
        tensors = safetensors.torch.load(data)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise _damaged(f, e) from None
    _check_sum(f, data, sha256)
    return tensors


def safetensors_metadata(file: str | Path) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file (after :func:`read_tensors` has checked it)."""
    f = Path(file)
    with open(f, "rb") as fh:
        n = int.from_bytes(fh.read(8), "little")
        try:
            return json.loads(fh.read(n)).get("__metadata__") or {}
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            raise DataError(f, None, "truncated or damaged safetensors header") from None


def _read_state(f: Path, sha256: str | None) -> dict:
    full = read_json(f)
    if not isinstance(full, dict):
        raise DataError(f, None, "expected a JSON object")
    _check_sum(f, _read_bytes(f), sha256)
    return full


# ---- directories --------------------------------------------------------------------------------
def _model_tensors(model: torch.nn.Module | dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    sd = model if isinstance(model, dict) else model.state_dict()
    return {k: v.detach().contiguous().cpu() for k, v in sd.items()}


def write_checkpoint(
    path: str | Path,
    model: torch.nn.Module | dict[str, torch.Tensor],
    meta: dict,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler=None,
    state: dict | None = None,
) -> Path:
    """Write a checkpoint directory atomically (temp dir + rename); returns ``path``.

    ``model``: a module (its state_dict) or the tensors themselves. Without ``optimizer`` only the
    weights and ``meta`` are written (an inference checkpoint). ``state`` holds JSON-serialisable
    trainer state; RNG states are added automatically. ``meta.json`` records the sha256 of every other
    file, so that reading finds a damaged one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        save_file(_model_tensors(model), str(tmp / MODEL_FILE))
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
        sums = {f.name: file_sha256(f) for f in sorted(tmp.iterdir())}
        (tmp / META_FILE).write_text(json.dumps({"format": FORMAT, **meta, SUMS: sums}, indent=1, sort_keys=True))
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
    """Whether ``path`` looks like a checkpoint directory (its files may still be damaged)."""
    path = Path(path)
    return (path / MODEL_FILE).is_file() or (path / META_FILE).is_file()


def read_meta(path: str | Path) -> dict:
    """The checkpoint's ``meta.json`` (with the files' sha256 under ``"sha256"`` when it records them)."""
    f = Path(path) / META_FILE
    if not f.is_file():
        raise DataError(f, None, "not a checkpoint (meta.json missing)")
    meta = read_json(f)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataError(f, "format", f"unsupported checkpoint format (expected {FORMAT})")
    if not isinstance(meta.get(SUMS, {}), dict):
        raise DataError(f, SUMS, "expected a JSON object of file digests")
    return meta


@dataclasses.dataclass
class Checkpoint:
    """A checkpoint read whole and checked, nothing applied yet (:func:`read_checkpoint`).

    ``state``: state.json (``optimizer`` joined back into a state_dict), None unless resumable."""

    path: Path
    meta: dict
    weights: dict[str, torch.Tensor]
    state: dict | None = None


def read_checkpoint(path: str | Path, resumable: bool = False) -> Checkpoint:
    """Read and check every file of a checkpoint (the optimizer and state too when ``resumable``).

    A missing, truncated or damaged file (size, safetensors header, sha256 recorded in meta.json,
    JSON, keys) is a one-line DataError naming it. Checkpoints written before the digests existed are
    checked for everything but the digests.
    """
    path = Path(path)
    meta = read_meta(path)
    sums = meta.get(SUMS, {})
    weights = read_tensors(path / MODEL_FILE, sums.get(MODEL_FILE))
    if not resumable:
        return Checkpoint(path, meta, weights)
    sf = path / STATE_FILE
    if not sf.is_file():
        raise DataError(sf, None, "not a resumable checkpoint (state.json missing)")
    full = _read_state(sf, sums.get(STATE_FILE))
    tensors = read_tensors(path / OPTIM_FILE, sums.get(OPTIM_FILE))
    try:
        full["optimizer"] = _join_optimizer(tensors, full["optimizer"])
        if not isinstance(full["rng"], dict) or not {"torch", "numpy", "python"} <= set(full["rng"]):
            raise KeyError("rng")
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise DataError(sf, None, f"incomplete resumable state ({type(e).__name__}: {e})") from None
    return Checkpoint(path, meta, weights, full)


def restore(ck: Checkpoint, optimizer=None, scheduler=None, restore_rng: bool = True) -> dict:
    """Apply a resumable checkpoint's optimizer, scheduler and RNG states; returns the trainer state."""
    if ck.state is None:
        raise DataError(ck.path / STATE_FILE, None, "not a resumable checkpoint (state.json missing)")
    if optimizer is not None:
        try:
            optimizer.load_state_dict(ck.state["optimizer"])
        except (ValueError, KeyError, RuntimeError) as e:
            raise DataError(ck.path / OPTIM_FILE, None, f"does not fit the optimizer ({e})") from None
    if scheduler is not None and ck.state.get("scheduler") is not None:
        scheduler.load_state_dict(ck.state["scheduler"])
    if restore_rng:
        set_rng_state(ck.state["rng"])
    return ck.state.get("trainer", {})


def load_into(model: torch.nn.Module, ck: Checkpoint) -> None:
    """Load a read checkpoint's weights into ``model`` (strict); DataError naming the file on a mismatch
    or on weights holding NaN (a diverged run's)."""
    nan = next((k for k, v in ck.weights.items() if v.is_floating_point() and bool(torch.isnan(v).any())), None)
    if nan is not None:
        raise DataError(ck.path / MODEL_FILE, nan, "weights hold NaN")
    try:
        model.load_state_dict(ck.weights, strict=True)
    except RuntimeError as e:
        first = str(e).strip().splitlines()
        raise DataError(
            ck.path / MODEL_FILE, None, f"weights do not fit the model: {' '.join(first[:2])[:300]}"
        ) from None


def load_weights(path: str | Path, model: torch.nn.Module) -> None:
    """Load ``model.safetensors`` into ``model`` (strict); DataError on a missing or damaged file or
    mismatched keys."""
    load_into(model, read_checkpoint(path))


def load_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler=None,
    restore_rng: bool = True,
) -> dict:
    """Load weights (and optimizer, scheduler, RNG when given/asked); returns the trainer state dict.
    Every file is read and checked before anything is applied."""
    resumable = optimizer is not None or scheduler is not None or restore_rng
    ck = read_checkpoint(path, resumable=resumable)
    load_into(model, ck)
    return restore(ck, optimizer, scheduler, restore_rng) if resumable else {}


# ---- the run's pointer file -----------------------------------------------------------------------
POINTER = "checkpoints.json"
KEPT = ("last", "previous", "best")  # pointer keys naming the checkpoint dirs that are kept


def read_pointer(run_dir: str | Path) -> dict:
    """``{"last": rel path | None, "previous": rel path | None, "best": rel path | None, ...}`` of a run
    directory ({} when absent). ``previous``, the periodic checkpoint before ``last``, is absent in
    pointers written before it existed. A damaged pointer (unreadable, not an object, a kept key that
    is not a path) is rebuilt from the ``ckpt/`` directories (:func:`rebuild_pointer`) with a one-line
    warning, and written back where it can be."""
    f = Path(run_dir) / POINTER
    if not f.exists():
        return {}
    try:
        ptr = read_json(f)
        if not isinstance(ptr, dict):
            raise DataError(f, None, "expected a JSON object")
        bad = next((k for k in KEPT if not isinstance(ptr.get(k), (str, type(None)))), None)
        if bad is not None:
            raise DataError(f, bad, f"expected a checkpoint path, got {ptr[bad]!r}"[:200])
        return ptr
    except DataError as e:
        ptr = rebuild_pointer(run_dir)
        try:
            if f.is_file():  # (a directory in its place is left there: the rebuilt pointer serves this command)
                write_json_atomic(f, ptr)
        except OSError:
            pass
        found = ", ".join(f"{k} {ptr[k]}" for k in KEPT if ptr.get(k)) or "no checkpoints"
        print(f"textdreamer: warning: {e}; rebuilt from {Path(run_dir) / 'ckpt'} ({found})", file=sys.stderr)
        return ptr


def _step_of(name: str) -> int:
    tail = name.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else -1


def rebuild_pointer(run_dir: str | Path) -> dict:
    """A pointer from the checkpoint directories under ``run_dir/ckpt``: ``last`` and ``previous`` the
    two periodic ones (``{prefix}_N``) of the highest N, ``best`` the ``best_N`` of the highest N, and
    ``best_score`` / ``best_{step key}`` from the trainer state of the newest readable periodic one."""
    ck = Path(run_dir) / "ckpt"
    dirs = sorted((d for d in ck.iterdir() if is_checkpoint(d)), key=lambda d: _step_of(d.name)) if ck.is_dir() else []
    periodic = [f"ckpt/{d.name}" for d in dirs if not d.name.startswith("best_")]
    best = [f"ckpt/{d.name}" for d in dirs if d.name.startswith("best_")]
    ptr: dict = {
        "last": periodic[-1] if periodic else None,
        "previous": periodic[-2] if len(periodic) > 1 else None,
        "best": best[-1] if best else None,
    }
    for rel in reversed(periodic):
        try:
            st = read_json(Path(run_dir) / rel / STATE_FILE)
            rec = st["trainer"]["best"]
            step_key = next(k for k in rec if k != "score")
            ptr |= {"best_score": rec["score"], f"best_{step_key}": rec[step_key]}
            break
        except (DataError, KeyError, TypeError, AttributeError, StopIteration):
            continue
    return ptr


def prune_checkpoints(run_dir: str | Path, keep) -> None:
    """Delete the directories under ``run_dir/ckpt`` whose ``ckpt/NAME`` is not in ``keep``."""
    ck = Path(run_dir) / "ckpt"
    if ck.is_dir():
        for d in ck.iterdir():
            if d.is_dir() and f"ckpt/{d.name}" not in keep:
                shutil.rmtree(d, ignore_errors=True)


def write_pointer(run_dir: str | Path, pointer: dict) -> None:
    """Atomically replace the pointer file, then delete checkpoint dirs it no longer names."""
    run_dir = Path(run_dir)
    write_json_atomic(run_dir / POINTER, pointer)
    prune_checkpoints(run_dir, {v for k, v in pointer.items() if k in KEPT and v})


def first_intact(run_dir: str | Path, candidates, resumable: bool = True) -> tuple[Checkpoint, list[str]]:
    """The first of ``candidates`` (paths relative to ``run_dir``) that reads whole, and the one-line
    errors of those before it; DataError naming every damaged file when none does."""
    run_dir, errors = Path(run_dir), []
    for rel in dict.fromkeys(c for c in candidates if c):
        try:
            return read_checkpoint(run_dir / rel, resumable=resumable), errors
        except DataError as e:
            errors.append(str(e))
    raise DataError(run_dir, None, f"no intact checkpoint to resume from ({'; '.join(errors) or 'none recorded'})")
