"""Stage 1: train a brain's query tokens, Q-Former and projections on its labels (``brain train``).

Reads ``root.labels_dir()/{brain}_train.jsonl`` (and ``{brain}_{cfg.val_split}.jsonl`` for validation),
the root's view features, and the frozen LM from ``--lm``. The steps run in :class:`~textdreamer.train.loop.TrainLoop`
(AdamW, linear warmup and cosine decay, gradient clipping); every ``eval_every`` steps: validation loss
and teacher-forced token accuracy on a fixed, seeded subset of the validation labels, then a checkpoint.

Brain directory (never pickle; checkpoints written by :mod:`textdreamer.checkpoint`):

    state.json            step, config, LM path + fingerprint, features, best metrics, and the checkpoints:
                          "checkpoint" (the last), "previous" (the one before), best["file"]
    checkpoints.json      the loop's pointer (the same checkpoints; absent in directories written before)
    ckpt/step_N/          resumable checkpoint: trainable weights only (query tokens, Q-Former,
                          projections), AdamW state, scheduler, RNG; the last two are kept
    ckpt/best_N/          the weights with the lowest validation loss (what :func:`~textdreamer.brains.trained.load_brain` loads)
    metrics.jsonl         {"step", "loss" (mean of the last LOG_EVERY steps), "lr", "grad_norm", ...} every
                          LOG_EVERY steps; {"step", "val_loss", "val_token_acc", "val_tokens", "val_s"} per validation

With ``brain.align_steps`` a fresh run first aligns the Q-Former without the LM (:mod:`textdreamer.brains.align`,
BLIP-2's first stage; records in ``align.jsonl``, its summary in state.json's "align"), then takes the LM steps
(``brain.freeze_aligned``: on W_p alone, the aligned Q-Former kept as it is).

``--resume`` continues from the last checkpoint, or from the previous one (a one-line warning naming
the damaged file) when the last does not read whole; the batch order is a function of (seed, epoch),
so a resumed run sees the batches an uninterrupted one would. Directories written before (flat
``weights-{step}.safetensors``, ``optim-{step}.safetensors``, ``best.safetensors``) still load and resume.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ..brain_config import BrainConfig
from ..brains.align import align_qformer, lm_pose_retrieval, pose_rank_loss
from ..brains.backbone import load_backbone
from ..brains.brain import Brain, make_brain
from ..brains.inputs import Observer, Sample, grouped_order, instruction_groups
from ..brains.labels import labels_path, read_labels
from ..brains.llm_sources import is_source
from ..brains.trained import STATE, brain_digest, load_trainable
from ..checkpoint import MODEL_FILE, STATE_FILE, read_tensors, safetensors_metadata
from ..config import compatible
from ..data.features import FeatureFile
from ..data.jsonio import read_json, write_json_atomic
from ..data.root import DatasetRoot
from ..errors import ConfigError, DataError
from .loop import TrainLoop, adamw, lr_schedule

LEGACY_BEST = "best.safetensors"  # the best weights of directories written before ckpt/best_N
LOG_EVERY = 10  # steps between training-loss lines in metrics.jsonl


def load_optimizer(opt: torch.optim.Optimizer, path: Path) -> None:
    """Restore an ``optim-{step}.safetensors`` of the format before :mod:`~textdreamer.checkpoint`
    (moments per parameter index + torch RNG, param groups in the metadata)."""
    tensors = read_tensors(path)
    try:
        groups = json.loads(safetensors_metadata(path)["param_groups"])
        state: dict[int, dict] = {}
        for k, v in tensors.items():
            if k != "rng.torch":
                _, i, name = k.split(".", 2)
                state.setdefault(int(i), {})[name] = v
        opt.load_state_dict({"state": state, "param_groups": groups})
    except (KeyError, ValueError, json.JSONDecodeError) as e:
        raise DataError(path, None, f"damaged or foreign optimizer state ({type(e).__name__}: {e})") from None
    if "rng.torch" in tensors:
        torch.set_rng_state(tensors["rng.torch"])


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
    obs = Observer.for_brain(root, feats, cfg)
    backbone = load_backbone(lm_dir)
    brain = make_brain(kind, backbone, cfg, feats.dim)
    train = _samples(_load_records(root, dataset, kind, "train"))
    if cfg.max_train_records:
        train = [train[i] for i in np.random.default_rng(cfg.seed).permutation(len(train))[: cfg.max_train_records]]
    val_all = _samples(_load_records(root, dataset, kind, cfg.val_split))
    val = [val_all[i] for i in sorted(np.random.default_rng(cfg.seed).permutation(len(val_all))[: cfg.max_val_records])]
    if cfg.freeze_aligned and not cfg.align_steps:
        raise ConfigError("brain.freeze_aligned needs brain.align_steps > 0 (the alignment it keeps)")
    if cfg.align_words and not (cfg.soft_words and cfg.align_steps):
        raise ConfigError(
            "brain.align_words needs brain.soft_words > 0 and brain.align_steps > 0 (the words it aligns)"
        )
    # with freeze_aligned the LM stage's optimizer holds W_p alone (the alignment, below, has its own)
    params = (
        list(brain.language_projection.parameters())
        if cfg.freeze_aligned
        else [p for p in brain.parameters() if p.requires_grad]
    )
    opt = adamw(params, cfg.lr, cfg.weight_decay)
    loop = TrainLoop(
        out,
        params,
        opt,
        torch.optim.lr_scheduler.LambdaLR(opt, lr_schedule(cfg.warmup, cfg.steps)),
        cfg.steps,
        cfg.grad_clip,
        log_every=LOG_EVERY,
        eval_every=cfg.eval_every,
        best_metric="val val_loss",
        best_mode="min",
        seed=cfg.seed,
        desc=f"brain {kind}",
    )
    meta = {
        "kind": kind,
        "dataset": dataset,
        "lm": str(lm_dir) if is_source(lm_dir) else str(Path(lm_dir).resolve()),  # a packaged LLM: by name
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
    resumed = False
    if resume and state_file.is_file():
        meta = read_json(state_file)
        if not compatible(meta.get("config"), dataclasses.asdict(cfg)) or meta.get("kind") != kind:
            raise ConfigError(f"{state_file}: --resume with a different brain or config than the checkpoint's")
        meta, resumed = _resume(brain, loop, out, meta), True
        log(f"brain train: resuming {kind} at step {meta['step']}")
    if cfg.align_steps and not resumed:
        meta["align"] = _align(brain, obs, train, val_all, cfg, out, log)  # every val record: whole runs
    if cfg.freeze_aligned:
        brain.freeze_all_but_projection()
    bs = cfg.batch_size
    per_epoch = max(len(train) // bs, 1)
    t0 = time.time() - meta["wall_s"]

    groups = instruction_groups(train) if cfg.records_per_instruction > 0 else None
    if cfg.rank_weight and cfg.records_per_instruction < 2:
        raise ConfigError("brain.rank_weight needs brain.records_per_instruction >= 2 (the poses it ranks)")

    def losses(batch) -> dict[str, torch.Tensor]:
        if not cfg.rank_weight:
            return {"loss": brain(batch)}
        r = pose_rank_loss(brain, batch)
        return {"total": r["lm"] + cfg.rank_weight * r["rank"], "loss": r["lm"], "rank_loss": r["rank"]} | {
            "rank_acc": r["rank_acc"]
        }

    def step() -> dict[str, float]:
        epoch, j = divmod(loop.step, per_epoch)
        rng = np.random.default_rng([cfg.seed, epoch])
        order = (
            rng.permutation(len(train)) if groups is None else grouped_order(groups, cfg.records_per_instruction, rng)
        )
        batch = obs.batch([train[i] for i in order[j * bs : (j + 1) * bs]])
        return loop.optimize(lambda: losses(batch))

    def evaluate() -> dict[str, dict]:
        meta["last"] = validate(brain, obs, val, bs)
        if cfg.rank_weight:  # the instruction's texts of the whole split are the candidates
            meta["last"] |= lm_pose_retrieval(brain, obs, val, val_all, 4 * bs)
        return {"val": meta["last"]}

    def save(new_best: bool) -> None:
        nonlocal meta
        meta = {**meta, "step": loop.step, "wall_s": round(time.time() - t0, 1)}
        ck_meta = {"kind": kind, "step": loop.step, "lm_fingerprint": meta["lm_fingerprint"]}
        state = {k: meta[k] for k in ("wall_s", "last")}
        loop.save(brain.trainable_state_dict(), ck_meta, state, new_best, lambda ptr: _write_state(out, meta, ptr))

    def postfix(rec: dict) -> dict:
        v = meta.get("last") or {}
        shown = {"loss": f"{rec['loss']:.3f}"} if "loss" in rec else {}
        return shown | ({"val": f"{v['val_loss']:.3f}", "acc": f"{v['val_token_acc']:.3f}"} if v else {})

    brain.train()
    loop.run(step, evaluate, save, postfix=postfix, resumed=resumed)
    log(
        f"brain train: {kind} best val loss {meta['best']['val_loss']:.4f}, token acc {meta['best']['val_token_acc']:.4f} "
        f"(step {meta['best']['step']}; {meta['wall_s']:.0f} s) -> {out}"
    )
    return meta


def _align(brain: Brain, obs: Observer, train: list, val: list, cfg: BrainConfig, out: Path, log) -> dict:
    """The Q-Former alignment stage (``brain.align_steps``) of a fresh run; its records go to align.jsonl."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "align.jsonl", "w", encoding="utf-8") as fh:

        def write(rec: dict) -> None:
            fh.write(json.dumps(rec) + "\n")
            fh.flush()

        result = align_qformer(brain, obs, train, val, cfg, write)
    v, b = result["val"], result["val_before"]
    log(
        f"brain train: aligned the Q-Former in {result['steps']} steps ({result['wall_s']:.0f} s): "
        f"{cfg.val_split} pose retrieval {b['pose_acc']:.3f} -> {v['pose_acc']:.3f} (chance {v['pose_chance']:.3f})"
    )
    return result


def _resume(brain: Brain, loop: TrainLoop, out: Path, meta: dict) -> dict:
    """Restore the last intact checkpoint (checkpoints.json, else the ones ``meta``, state.json, records);
    returns the state at its step."""
    if meta.get("best"):  # checkpoints written before the loop kept the best in state.json only
        loop.best = {"score": meta["best"]["val_loss"], "step": meta["best"]["step"]}
    if "checkpoint" not in meta:  # written before train/checkpoint.py: flat weights-/optim- files
        for key in ("weights", "optimizer"):
            if not meta.get(key):
                raise DataError(out / STATE, key, "no checkpoint recorded")
        load_trainable(brain, read_tensors(out / meta["weights"]), out / meta["weights"])
        load_optimizer(loop.optimizer, out / meta["optimizer"])
        with warnings.catch_warnings():  # replay the schedule to the resumed step
            warnings.simplefilter("ignore")
            for _ in range(meta["step"]):
                loop.scheduler.step()
        loop.step = meta["step"]
        return meta
    st = loop.resume(
        lambda ck: load_trainable(brain, ck.weights, ck.path / MODEL_FILE), [meta["checkpoint"], meta.get("previous")]
    )
    try:
        return {**meta, **{k: st[k] for k in ("step", "wall_s", "last")}}
    except KeyError as e:
        raise DataError(out / loop.last / STATE_FILE, "trainer", f"no {e} recorded") from None


def _write_state(out: Path, meta: dict, pointer: dict) -> None:
    """state.json after the loop wrote a checkpoint (``pointer``: its checkpoints.json to be); removes
    the flat files of a directory written before ckpt/."""
    legacy = [meta.pop(k, None) for k in ("weights", "optimizer")]
    if pointer.get("best_step") == meta["step"]:
        best = out / pointer["best"] / MODEL_FILE
        meta["best"] = {
            "step": meta["step"],
            **meta["last"],
            "file": best.relative_to(out).as_posix(),
            "digest": brain_digest(best, meta["lm_fingerprint"], meta["kind"]),
        }
    elif meta["best"]["file"] != LEGACY_BEST:  # a best of state.json only (written before checkpoints.json)
        pointer.setdefault("best", Path(meta["best"]["file"]).parent.as_posix())
    meta["checkpoint"], meta["previous"] = pointer["last"], pointer.get("previous")
    write_json_atomic(out / STATE, meta, indent=1)
    for f in legacy + ([LEGACY_BEST] if meta["best"]["file"] != LEGACY_BEST else []):
        if f and (out / f).is_file():
            (out / f).unlink()
