"""Pretraining of the embedded LM (``lm pretrain``): the objective of :mod:`textdreamer.brains.pretrain`
run in :class:`~textdreamer.train.loop.TrainLoop` (AdamW, linear warmup and cosine decay, clip 1.0).

Output directory::

    config.json, model.safetensors, tokenizer files    ``save_pretrained`` of the T5 and its tokenizer
                                                       (what ``load_backbone`` reads), written at the end
    pretrain_metrics.json   held-out loss, unigram baseline, corpus summary (the report reads it)
    pretrain_log.jsonl      {"step", "loss", "lr", "grad_norm", ...} per step, with "heldout_loss" every
                            ``lm.eval_every`` steps and at the end
    checkpoints.json, ckpt/step_N/   resumable checkpoints every ``lm.eval_every`` steps, the last two:
                            trained weights, AdamW, scheduler, RNG, the batch generator and order

``resume=True`` (``lm pretrain --resume``) continues from the last intact checkpoint; the corpus split,
tokenizer and held-out batches are functions of the seed, rebuilt the same, so a resumed run reaches
the uninterrupted one's weights.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch
from transformers import T5ForConditionalGeneration

from ..brain_config import LMConfig
from ..brains import minilm_lm
from ..brains.pretrain import corrupt_batch, heldout_loss, pack, t5_config, train_corpus, unigram_baseline
from ..brains.tokenizer import sentinel_ids, train_tokenizer
from ..checkpoint import META_FILE, MODEL_FILE, POINTER, Checkpoint
from ..data.jsonio import write_json_atomic
from ..data.root import DatasetRoot
from ..errors import ConfigError, DataError
from .loop import TrainLoop, adamw, lr_schedule

LOG_FILE = "pretrain_log.jsonl"


def _vocab_digest(tokenizer) -> str:
    return hashlib.sha256(json.dumps(tokenizer.get_vocab(), sort_keys=True).encode()).hexdigest()[:16]


def _load_trained(model: torch.nn.Module, ck: Checkpoint) -> None:
    """Copy a checkpoint's tensors into the model's trained parameters (the same names, no other)."""
    trained = {n: p for n, p in model.named_parameters() if p.requires_grad}
    if set(ck.weights) != set(trained):
        odd = sorted(set(ck.weights) ^ set(trained))[0]
        raise DataError(ck.path / MODEL_FILE, odd, "weights do not fit the LM (another lm config)")
    with torch.no_grad():
        for n, p in trained.items():
            p.copy_(ck.weights[n])


def pretrain_lm(
    root: DatasetRoot, dataset: str, cfg: LMConfig, out: str | Path, log=print, resume: bool = False
) -> dict:
    """Train the tokenizer and the T5 on the train split's text; save both to ``out``; return the metrics."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    if cfg.encoder not in ("t5", "minilm"):
        raise ConfigError(f"lm.encoder: expected t5 or minilm, got {cfg.encoder!r}")
    if cfg.encoder == "minilm" and cfg.seq_len + 1 > 512:
        raise ConfigError(f"lm.seq_len {cfg.seq_len}: the MiniLM encoder has 512 positions")
    texts, info = train_corpus(root, dataset, with_labels=cfg.corpus_labels)
    if len(texts) < 20:
        raise DataError(
            root.path / "annotations" / f"{dataset}_train.json",
            None,
            f"only {len(texts)} distinct train texts: too few to pretrain an LM",
        )
    order = rng.permutation(len(texts))
    n_held = max(int(round(len(texts) * cfg.heldout_frac)), 4)
    held_texts = [texts[i] for i in order[:n_held]]
    train_texts = [texts[i] for i in order[n_held:]]
    if cfg.encoder == "minilm":  # MiniLM's own WordPiece vocabulary, [unusedK] sentinels
        tokenizer = minilm_lm.minilm_tokenizer()
        sent = minilm_lm.sentinel_ids(tokenizer, cfg.extra_ids)
    else:
        tokenizer = train_tokenizer(train_texts, cfg.vocab_size, cfg.extra_ids)
        sent = sentinel_ids(tokenizer, cfg.extra_ids)
    eos, pad = tokenizer.eos_token_id, tokenizer.pad_token_id
    train_chunks, held_chunks = pack(train_texts, tokenizer, cfg.seq_len), pack(held_texts, tokenizer, cfg.seq_len)
    if not train_chunks or not held_chunks:
        raise DataError(root.path, dataset, "train text too short to form pretraining sequences")
    held_rng = np.random.default_rng(cfg.seed + 1)
    bs = cfg.batch_size
    held = [
        corrupt_batch(held_chunks[i : i + bs], cfg, sent, eos, pad, held_rng)
        for i in range(0, min(len(held_chunks), 32 * bs), bs)
    ]
    base_train = [
        corrupt_batch(train_chunks[i : i + bs], cfg, sent, eos, pad, held_rng) for i in range(0, len(train_chunks), bs)
    ]
    baseline = unigram_baseline(base_train, held, len(tokenizer))

    if cfg.encoder == "minilm":  # the MiniLM stays frozen (and in eval mode): only the decoder learns
        model = minilm_lm.build_minilm_t5(
            tokenizer, cfg.num_decoder_layers, cfg.num_heads, cfg.d_kv, cfg.d_ff, cfg.dropout, cfg.seed
        )
    else:
        model = T5ForConditionalGeneration(t5_config(cfg, tokenizer))
    model.train()
    trained = [p for p in model.parameters() if p.requires_grad]
    opt = adamw(trained, cfg.lr, cfg.weight_decay)
    loop = TrainLoop(
        out,
        trained,
        opt,
        torch.optim.lr_scheduler.LambdaLR(opt, lr_schedule(cfg.warmup, cfg.steps)),
        cfg.steps,
        1.0,
        log_file=LOG_FILE,
        merge_eval=True,
        eval_every=cfg.eval_every,
        seed=cfg.seed,
        desc="lm pretrain",
    )
    ck_meta = {"lm": dataclasses.asdict(cfg), "dataset": dataset, "vocab_digest": _vocab_digest(tokenizer)}
    data = {"perm": rng.permutation(len(train_chunks)), "pos": 0, "heldout_loss": None}
    st = None
    if resume:
        st = loop.resume(lambda ck: _check_and_load(model, ck, ck_meta))
    else:  # a fresh run: the checkpoints of an earlier one go
        (out / POINTER).unlink(missing_ok=True)
    if st is not None:
        rng.bit_generator.state = st["rng"]
        data = {"perm": np.asarray(st["perm"]), "pos": int(st["pos"]), "heldout_loss": st["heldout_loss"]}
        t0 -= float(st["wall_s"])
        log(f"lm pretrain: resuming at step {loop.step}")

    def step() -> dict[str, float]:
        if data["pos"] + bs > len(data["perm"]):
            data["perm"], data["pos"] = rng.permutation(len(train_chunks)), 0
        idx = data["perm"][data["pos"] : data["pos"] + bs]
        data["pos"] += bs
        batch = corrupt_batch([train_chunks[i] for i in idx], cfg, sent, eos, pad, rng, cfg.full_target_frac)
        return loop.optimize(lambda: {"loss": model(**batch).loss})

    def evaluate() -> dict[str, dict]:
        data["heldout_loss"] = heldout_loss(model, held)
        return {"heldout": {"heldout_loss": data["heldout_loss"]}}

    def save(new_best: bool) -> None:
        state = {
            "rng": rng.bit_generator.state,
            "perm": data["perm"].tolist(),
            "pos": data["pos"],
            "heldout_loss": data["heldout_loss"],
            "wall_s": round(time.time() - t0, 1),
        }
        weights = {n: p for n, p in model.named_parameters() if p.requires_grad}
        loop.save(weights, {**ck_meta, "step": loop.step}, state, new_best)

    def postfix(rec: dict) -> dict:
        shown = {"loss": f"{rec['loss']:.3f}"} if "loss" in rec else {}
        return shown | ({"heldout": f"{data['heldout_loss']:.3f}"} if data["heldout_loss"] is not None else {})

    loop.run(step, evaluate, save, postfix=postfix, resumed=st is not None)
    model.eval()
    model.save_pretrained(str(out))
    tokenizer.save_pretrained(str(out))
    metrics = {
        "heldout_loss": round(data["heldout_loss"], 5) if data["heldout_loss"] is not None else None,
        "unigram_baseline": round(baseline, 5),
        "steps": cfg.steps,
        "train_texts": len(train_texts),
        "heldout_texts": len(held_texts),
        "train_sequences": len(train_chunks),
        "heldout_sequences": sum(len(b["labels"]) for b in held),
        "encoder": cfg.encoder,
        "vocab": len(tokenizer),
        "parameters": sum(p.numel() for p in model.parameters()),
        "trained_parameters": sum(p.numel() for p in trained),
        "wall_s": round(time.time() - t0, 1),
        "corpus": {k: v for k, v in info.items() if k != "scans"},
        "train_scans": info["scans"],
    }
    write_json_atomic(out / "pretrain_metrics.json", metrics, indent=1)
    log(
        f"lm pretrain: held-out loss {metrics['heldout_loss']:.3f} vs unigram baseline {baseline:.3f} nats "
        f"({len(train_texts)} train texts, {cfg.steps} steps, {metrics['wall_s']} s) -> {out}"
    )
    return metrics


def _check_and_load(model: torch.nn.Module, ck: Checkpoint, want: dict) -> None:
    """A checkpoint of this config and tokenizer (ConfigError naming its meta.json otherwise), loaded."""
    for key in ("lm", "dataset", "vocab_digest"):
        if ck.meta.get(key) != want[key]:
            raise ConfigError(f"{ck.path / META_FILE}: --resume with another {key} than the checkpoint's")
    _load_trained(model, ck)
