"""Stage 1: train a brain's query tokens, Q-Former and projections on its labels (``brain train``).

Reads ``root.labels_dir()/{brain}_train.jsonl`` (and ``{brain}_{cfg.val_split}.jsonl`` for validation),
the root's view features, and the frozen LM from ``--lm``. AdamW with linear warmup and cosine decay,
gradient clipping; every ``eval_every`` steps: validation loss and teacher-forced token accuracy on a
fixed, seeded subset of the validation labels, then a checkpoint.

Checkpoint directory (never pickle; every file written to a temporary name and renamed):

    state.json                 step, config, LM path + fingerprint, features, file names, best metrics
    weights-{step}.safetensors trainable weights only (query tokens, Q-Former, projections)
    optim-{step}.safetensors   AdamW moments + torch RNG state; param groups in the metadata
    best.safetensors           the weights with the lowest validation loss (what :func:`~textdreamer.brains.trained.load_brain` loads)
    metrics.jsonl              one line per logged step / validation

``--resume`` continues from ``state.json``: the batch order is a function of (seed, epoch), so a
resumed run sees the batches an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from ..brain_config import BrainConfig
from ..brains.backbone import load_backbone
from ..brains.brain import Brain, make_brain
from ..brains.inputs import Observer, Sample
from ..brains.labels import labels_path, read_labels
from ..brains.pretrain import warmup_cosine
from ..brains.trained import STATE
from ..data.features import FeatureFile
from ..data.jsonio import read_json, write_json_atomic
from ..data.root import DatasetRoot
from ..errors import ConfigError, DataError

BEST = "best.safetensors"
LOG_EVERY = 10  # steps between training-loss lines in metrics.jsonl


def _save_atomic(tensors: dict[str, torch.Tensor], path: Path, metadata: dict | None = None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp), metadata=metadata)
    tmp.replace(path)


def save_optimizer(opt: torch.optim.Optimizer, path: Path) -> None:
    """AdamW state as safetensors (moments per parameter index) + torch RNG; groups in the metadata."""
    sd = opt.state_dict()
    tensors = {
        f"state.{i}.{name}": (v if torch.is_tensor(v) else torch.tensor(v))
        for i, st in sd["state"].items()
        for name, v in st.items()
    }
    tensors["rng.torch"] = torch.get_rng_state()
    _save_atomic(tensors, path, {"param_groups": json.dumps(sd["param_groups"])})


def load_optimizer(opt: torch.optim.Optimizer, path: Path) -> None:
    with safe_open(str(path), framework="pt") as f:
        groups = json.loads(f.metadata()["param_groups"])
        state: dict[int, dict] = {}
        for k in f.keys():
            if k == "rng.torch":
                torch.set_rng_state(f.get_tensor(k))
                continue
            _, i, name = k.split(".", 2)
            state.setdefault(int(i), {})[name] = f.get_tensor(k)
    opt.load_state_dict({"state": state, "param_groups": groups})


def brain_digest(weights_file: Path, lm_fingerprint: str, kind: str) -> str:
    """Short hash identifying a trained brain: its weights, its LM and its kind (the cache key)."""
    h = hashlib.sha256(weights_file.read_bytes())
    h.update(f"{lm_fingerprint}:{kind}".encode())
    return h.hexdigest()[:16]


def _samples(records: list[dict]) -> list[Sample]:
    return [Sample(r["instruction"], r["scan"], r["viewpoint"], float(r["heading"]), r["target"]) for r in records]


@torch.no_grad()
def validate(brain: Brain, obs: Observer, samples: list[Sample], batch_size: int) -> dict:
    """Token-weighted validation loss and teacher-forced token accuracy."""
    was = brain.training
    brain.eval()
    tot = correct = n = 0
    for i in range(0, len(samples), batch_size):
        loss, c, k = brain.loss_and_accuracy(obs.batch(samples[i : i + batch_size]))
        tot += loss.item() * k
        correct += c
        n += k
    brain.train(was)
    return {"val_loss": round(tot / max(n, 1), 5), "val_token_acc": round(correct / max(n, 1), 5), "val_tokens": n}


def _load_records(root: DatasetRoot, dataset: str, kind: str, split: str) -> list[dict]:
    recs = read_labels(labels_path(root, kind, split), dataset)
    if not recs:
        raise DataError(labels_path(root, kind, split), dataset, "no label records of this dataset")
    return recs


def train_brain(
    kind: str,
    root: DatasetRoot,
    dataset: str,
    lm_dir: str | Path,
    cfg: BrainConfig,
    out: str | Path,
    features: str | None = None,
    resume: bool = False,
    log=print,
) -> dict:
    """Train one brain; returns the final state (best validation metrics included)."""
    out = Path(out)
    state_file = out / STATE
    if state_file.is_file() and not resume:
        raise ConfigError(f"{out}: a brain checkpoint exists there (pass --resume to continue, or another --out)")
    feats = FeatureFile(root.feature_file(features))
    obs = Observer(root, feats)
    backbone = load_backbone(lm_dir)
    brain = make_brain(kind, backbone, cfg, feats.dim)
    train = _samples(_load_records(root, dataset, kind, "train"))
    if cfg.max_train_records:
        train = [train[i] for i in np.random.default_rng(cfg.seed).permutation(len(train))[: cfg.max_train_records]]
    val_all = _samples(_load_records(root, dataset, kind, cfg.val_split))
    val = [val_all[i] for i in sorted(np.random.default_rng(cfg.seed).permutation(len(val_all))[: cfg.max_val_records])]
    params = [p for p in brain.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(cfg.warmup, cfg.steps))
    meta = {
        "kind": kind,
        "dataset": dataset,
        "lm": str(Path(lm_dir).resolve()),
        "lm_fingerprint": backbone.fingerprint,
        "lm_kind": backbone.kind,
        "features": str(feats.path.resolve()),
        "feature_name": feats.name,
        "feature_dim": feats.dim,
        "config": dataclasses.asdict(cfg),
        "train_records": len(train),
        "val_records": len(val),
        "step": 0,
        "best": None,
        "wall_s": 0.0,
    }
    if resume and state_file.is_file():
        meta = read_json(state_file)
        if meta["config"] != dataclasses.asdict(cfg) or meta["kind"] != kind:
            raise ConfigError(f"{state_file}: --resume with a different brain or config than the checkpoint's")
        brain.load_trainable_state_dict(load_file(str(out / meta["weights"])))
        load_optimizer(opt, out / meta["optimizer"])
        with warnings.catch_warnings():  # replay the schedule to the resumed step
            warnings.simplefilter("ignore")
            for _ in range(meta["step"]):
                sched.step()
        log(f"brain train: resuming {kind} at step {meta['step']}")
    out.mkdir(parents=True, exist_ok=True)
    bs, step0 = cfg.batch_size, meta["step"]
    per_epoch = max(len(train) // bs, 1)
    t0 = time.time() - meta["wall_s"]
    brain.train()
    with open(out / "metrics.jsonl", "a") as mlog:
        bar = tqdm(
            range(step0, cfg.steps),
            desc=f"brain {kind}",
            unit="step",
            dynamic_ncols=True,
            initial=step0,
            total=cfg.steps,
        )
        for step in bar:
            epoch, j = divmod(step, per_epoch)
            order = np.random.default_rng([cfg.seed, epoch]).permutation(len(train))
            batch = obs.batch([train[i] for i in order[j * bs : (j + 1) * bs]])
            loss = brain(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            sched.step()
            done = step + 1
            if done % LOG_EVERY == 0:
                mlog.write(
                    json.dumps({"step": done, "loss": round(loss.item(), 5), "lr": sched.get_last_lr()[0]}) + "\n"
                )
            if done % cfg.eval_every == 0 or done == cfg.steps:
                v = validate(brain, obs, val, bs)
                mlog.write(json.dumps({"step": done, **v}) + "\n")
                mlog.flush()
                bar.set_postfix(loss=f"{loss.item():.3f}", val=f"{v['val_loss']:.3f}", acc=f"{v['val_token_acc']:.3f}")
                meta = _checkpoint(brain, opt, out, meta, done, v, time.time() - t0)
    log(
        f"brain train: {kind} best val loss {meta['best']['val_loss']:.4f}, token acc {meta['best']['val_token_acc']:.4f} "
        f"(step {meta['best']['step']}; {meta['wall_s']:.0f} s) -> {out}"
    )
    return meta


def _checkpoint(brain: Brain, opt, out: Path, meta: dict, step: int, val: dict, wall: float) -> dict:
    old = (meta.get("weights"), meta.get("optimizer"))
    weights, optim = f"weights-{step}.safetensors", f"optim-{step}.safetensors"
    sd = brain.trainable_state_dict()
    _save_atomic(sd, out / weights)
    save_optimizer(opt, out / optim)
    meta = {**meta, "step": step, "weights": weights, "optimizer": optim, "wall_s": round(wall, 1), "last": val}
    if meta["best"] is None or val["val_loss"] < meta["best"]["val_loss"]:
        _save_atomic(sd, out / BEST)
        meta["best"] = {
            "step": step,
            **val,
            "file": BEST,
            "digest": brain_digest(out / BEST, meta["lm_fingerprint"], meta["kind"]),
        }
    write_json_atomic(out / STATE, meta, indent=1)
    for f in old:
        if f and f not in (weights, optim) and (out / f).is_file():
            (out / f).unlink()
    return meta
