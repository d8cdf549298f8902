"""One rank of the multi-process tests (tests/test_distributed.py), launched by torchrun.

    python -m torch.distributed.run --nproc_per_node=2 tests/dist_worker.py validate ROOT CKPT OUT [key=value ...]
    python -m torch.distributed.run --nproc_per_node=2 tests/dist_worker.py train ROOT RUN OUT [key=value ...]

``validate``: load CKPT's weights, run the sharded validation; rank 0 writes OUT/val.json.
``train``: train into RUN; every rank writes its final weights and
(as ``grad.NAME``) last gradients to OUT/rank{r}.safetensors, rank 0
writes OUT/train.json (the run's result).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

from textdreamer.checkpoint import load_weights
from textdreamer.config import load_config
from textdreamer.train import distributed
from textdreamer.train.policy_trainer import PolicyTrainer


def validation_trainer(root, ckpt, overrides: list[str], scratch) -> PolicyTrainer:
    """A trainer holding ``ckpt``'s weights, its instructions encoded as ``run()`` encodes them."""
    tr = PolicyTrainer(load_config("tiny", overrides), root, "R2R", scratch, progress=False)
    load_weights(ckpt, tr.model)
    tr.texts.add(
        [(ep.instr_id, ep.instruction) for ep in tr.train_eps]
        + [(ep.instr_id, ep.instruction) for eps in tr.val_eps.values() for ep in eps]
    )
    return tr


def main(argv: list[str]) -> int:
    torch.set_num_threads(1)
    mode, root, path, out, *overrides = argv
    out = Path(out)
    try:
        if mode == "validate":
            tr = validation_trainer(root, path, overrides, out / "scratch")
            res = tr.validate()
            if tr.rank == 0:
                (out / "val.json").write_text(json.dumps({"world": tr.world, "val": res}))
        elif mode == "train":
            tr = PolicyTrainer(load_config("tiny", overrides), root, "R2R", path, progress=False)
            res = tr.run()
            grads = {f"grad.{n}": p.grad for n, p in tr.model.named_parameters() if p.grad is not None}
            save_file(
                {k: v.detach().contiguous() for k, v in (tr.model.state_dict() | grads).items()},
                str(out / f"rank{tr.rank}.safetensors"),
            )
            if tr.rank == 0:
                (out / "train.json").write_text(json.dumps({"world": tr.world, **res}))
        else:
            raise SystemExit(f"unknown mode {mode!r}")
    finally:
        distributed.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
