"""Devices and process groups for multi-process training (``torchrun``); a no-op in one process.

Launch policy training on N processes of one machine (gloo on CPU, nccl with one GPU per process)::

    torchrun --standalone --nproc_per_node=2 -m textdreamer.cli policy train --root ROOT --dataset R2R \\
        --config cpu --out runs/policy_ddp --quiet

(``python -m torch.distributed.run`` is the same launcher.) ``train.batch_size`` stays the global
batch: every rank draws the same batch and runs ``batch[r::N]`` (validation splits are sharded the
same way and gathered on rank 0); rank 0 alone writes the run directory. :func:`setup` reads torchrun's
``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` / ``MASTER_ADDR`` / ``MASTER_PORT``; without them (a
plain ``textdreamer policy train``) nothing is initialised and every helper below returns what one
process would (``shard`` the whole list, ``gather_objects`` ``[obj]``, collectives do nothing), so a
single-process run draws the same RNG stream and reaches the same weights as before.

Gradient sync is a manual all-reduce (:func:`all_reduce_grads`) rather than a
``DistributedDataParallel`` wrapper: the rollout calls the model's methods (``encode_panorama``,
``navigate``, ...) many times per iteration and never ``forward()``, so DDP's reducer hooks would
not fire, and a parameter may be used on one rank's episodes and not on another's (the ATD
``injection``, STOP-only steps). One flat all-reduce after ``backward()`` sums the gradients of
every parameter that has one on any rank; with each rank's loss weighted by its share of the
global batch, the sum is the gradient of the whole batch's loss (DDP's averaging, exact also when
the shards differ in size). Every rank then clips and steps identically, so weights stay in sync.

Each rank has its own RNG stream (:func:`rank_seed`; rank 0 keeps the single-process one) for PID
sampling and dropout; checkpoints store the other ranks' CPU RNG states, so a resumed run with the
same N continues exactly (CUDA RNG states are not checkpointed).
"""

from __future__ import annotations

import contextlib
import os

import numpy as np
import torch
import torch.distributed as dist

from ..errors import ConfigError

DEVICES = ("auto", "cpu", "cuda")


# ---- ranks -------------------------------------------------------------------------------------
def launched() -> bool:
    """True under a multi-process launcher (``WORLD_SIZE`` > 1 in the environment)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def active() -> bool:
    """True when this process is in an initialised process group of more than one rank."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank() -> int:
    return dist.get_rank() if active() else 0


def world_size() -> int:
    return dist.get_world_size() if active() else 1


def local_rank() -> int:
    return int(os.environ.get("LOCAL_RANK", "0"))


def is_main() -> bool:
    """Rank 0 (or the only process): the one that writes files, logs and progress bars."""
    return rank() == 0


def rank_seed(seed: int, *extra: int) -> int:
    """A seed of rank r's own RNG stream (ranks > 0 sample and drop out independently of rank 0)."""
    return int(np.random.SeedSequence([seed, rank(), *extra]).generate_state(1)[0])


# ---- setup -------------------------------------------------------------------------------------
def resolve_device(name: str) -> torch.device:
    """``train.device`` -> a torch device: "auto" is CUDA when available; CUDA is ``cuda:LOCAL_RANK``."""
    if name not in DEVICES:
        raise ConfigError(f"config key train.device: expected one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError("config key train.device: cuda asked for but CUDA is not available")
    return torch.device("cuda", local_rank())


def setup(device: str = "auto") -> torch.device:
    """Resolve the device and, under torchrun, join the process group (nccl on CUDA, gloo on CPU)."""
    dev = resolve_device(device)
    if launched() and not dist.is_initialized():
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")  # env:// from torchrun
    return dev


def cleanup() -> None:
    """Leave the process group (no-op when none)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def autocast(device: torch.device):
    """bf16 autocast on CUDA; nothing (a null context) on CPU."""
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()


# ---- collectives -------------------------------------------------------------------------------
def barrier() -> None:
    if active():
        dist.barrier()


def shard(items: list) -> list:
    """This rank's items: ``items[rank::world]`` (all of them in one process)."""
    return list(items[rank() :: world_size()])


def gather_objects(obj, dst: int = 0) -> list | None:
    """``[obj of rank 0, obj of rank 1, ...]`` on ``dst``, None on the other ranks (``[obj]`` alone)."""
    if not active():
        return [obj]
    out = [None] * world_size() if rank() == dst else None
    dist.gather_object(obj, out, dst=dst)
    return out


def all_gather_objects(obj) -> list:
    """``[obj of rank 0, obj of rank 1, ...]`` on every rank."""
    if not active():
        return [obj]
    out = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj, src: int = 0):
    """``src``'s ``obj`` on every rank."""
    if not active():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def broadcast_module(module: torch.nn.Module, src: int = 0) -> None:
    """Copy ``src``'s parameters and buffers into every rank's ``module`` (in place)."""
    if not active():
        return
    with torch.no_grad():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, src=src)


def sum_floats(values: dict[str, float]) -> dict[str, float]:
    """Sum a dict of floats over ranks (same keys on every rank); unchanged in one process."""
    if not active():
        return dict(values)
    keys = sorted(values)
    dev = torch.device("cuda", local_rank()) if dist.get_backend() == "nccl" else torch.device("cpu")
    vec = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=dev)
    dist.all_reduce(vec)
    return dict(zip(keys, vec.tolist()))


def all_reduce_grads(params) -> None:
    """Sum ``.grad`` over ranks in place with one flat all-reduce.

    A parameter with a gradient on some rank only gets zeros on the others before the sum; one with
    no gradient on any rank keeps ``grad=None`` (AdamW then skips it, as it does in one process).
    """
    if not active():
        return
    params = [p for p in params if p.requires_grad]
    if not params:
        return
    has = torch.tensor([float(p.grad is not None) for p in params], device=params[0].device)
    dist.all_reduce(has)
    live = [p for p, h in zip(params, has.tolist()) if h > 0]
    if not live:
        return
    for p in live:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in live])
    dist.all_reduce(flat)
    off = 0
    for p in live:
        n = p.numel()
        p.grad.copy_(flat[off : off + n].view_as(p.grad))
        off += n
