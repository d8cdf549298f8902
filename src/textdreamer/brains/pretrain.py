"""Embedded LM: a small T5 pretrained in-project with span corruption on train-split text only.

Corpus (:func:`train_corpus`): the instructions of ``{DS}_train.json`` and the per-view captions
(BLIP global captions and dense captions) of the viewpoints of the scans that the train split uses.
No val/test instruction is read, and no caption of a scan outside the train split.

Objective (Raffel et al. 2020, T5 Sec. 3.1.4): texts are tokenized, joined with ``</s>`` and packed
into sequences of ``seq_len`` tokens; ``noise_density`` of each sequence is masked in spans of mean
length ``mean_span``. Input: the unmasked tokens with each span replaced by a sentinel; target: each
sentinel followed by its span, then ``</s>``. A fraction ``full_target_frac`` of the training
sequences instead is cut to ``full_target_len`` tokens, loses ``noise_density`` of its tokens in the
input (no sentinels) and has the whole cut sequence as target (BART's token deletion):
span corruption alone never teaches the decoder to write free text (its outputs are sentinel
patterns), and the brains, which only steer the frozen LM through soft prompts, need a decoder that
writes sentences. Held-out: a seeded slice of the train texts
(``heldout_frac``) never used for training; its loss is compared with the unigram baseline (the
cross-entropy of the held-out target tokens under the add-one-smoothed unigram frequencies of the
training targets); both are measured on span-corruption targets only.

``lm.encoder=minilm`` keeps everything above but the model: the encoder is the packaged pretrained
MiniLM-L6, frozen, with its WordPiece tokenizer (``[unusedK]`` sentinels), and only a T5 decoder of
width 384 is trained (:mod:`.minilm_lm`); the directory loads through ``load_backbone`` as ``minilm_t5``.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm
from transformers import T5Config, T5ForConditionalGeneration

from ..brain_config import LMConfig
from ..data.jsonio import write_json_atomic
from ..data.root import DatasetRoot
from ..errors import ConfigError, DataError
from . import minilm_lm
from .tokenizer import sentinel_ids, train_tokenizer


def caption_texts(root: DatasetRoot, scan: str) -> list[str]:
    """All global and dense caption strings of one scan's viewpoints (empty if it has no caption file)."""
    if not root.captions_file(scan).is_file():
        return []
    out = []
    for views in root.captions(scan).values():
        for view in views.values():
            if view.get("global_cap"):
                out.append(view["global_cap"])
            out += [d["caption"] for d in view.get("dense_cap", []) if d.get("caption")]
    return out


def train_corpus(root: DatasetRoot, dataset: str) -> tuple[list[str], dict]:
    """Deduplicated train-split texts (instructions + train-scan captions) and a summary of their origin."""
    episodes = root.episodes(dataset, "train")
    instructions = [ep.instruction for ep in episodes]
    scans = sorted({ep.scan for ep in episodes})
    captions = [c for s in scans for c in caption_texts(root, s)]
    texts = list(dict.fromkeys(t.strip() for t in instructions + captions if t.strip()))
    info = {
        "dataset": dataset,
        "split": "train",
        "scans": scans,
        "instructions": len(instructions),
        "captions": len(captions),
        "distinct_texts": len(texts),
    }
    return texts, info


# ---- span corruption ---------------------------------------------------------------------------------
def _segment(n_items: int, n_segments: int, rng: np.random.Generator) -> np.ndarray:
    """Random partition of n_items into n_segments positive lengths."""
    first = np.arange(n_items - 1) < n_segments - 1
    rng.shuffle(first)
    seg = np.cumsum(np.concatenate([[0], first]))
    return np.bincount(seg, minlength=n_segments)


def noise_mask(length: int, density: float, mean_span: float, rng: np.random.Generator) -> np.ndarray:
    """[length] bool, True on masked tokens: ~density*length tokens in spans of mean length mean_span."""
    n_noise = min(max(int(round(length * density)), 1), length - 1)
    n_spans = max(min(int(round(n_noise / mean_span)), n_noise, length - n_noise), 1)
    noise = _segment(n_noise, n_spans, rng)
    keep = _segment(length - n_noise, n_spans, rng)
    lens = np.stack([keep, noise], 1).reshape(-1)
    starts = np.zeros(length, dtype=bool)
    starts[np.cumsum(lens)[:-1]] = True
    return np.cumsum(starts) % 2 == 1


def span_corrupt(ids: np.ndarray, mask: np.ndarray, sentinels: list[int], eos: int) -> tuple[list[int], list[int]]:
    """(input ids, target ids) of one sequence: spans -> sentinels in the input, sentinel + span in the target."""
    inp, tgt, k = [], [], 0
    for i, (tok, m) in enumerate(zip(ids.tolist(), mask.tolist())):
        if m:
            if i == 0 or not mask[i - 1]:
                if k >= len(sentinels):
                    raise ValueError(f"more spans than the {len(sentinels)} sentinel tokens")
                inp.append(sentinels[k])
                tgt.append(sentinels[k])
                k += 1
            tgt.append(tok)
        else:
            inp.append(tok)
    return inp + [eos], tgt + [eos]


def pack(texts: list[str], tokenizer, seq_len: int) -> list[np.ndarray]:
    """Tokenize texts, join them with </s> and cut the stream into [seq_len] chunks (a shorter tail kept)."""
    eos = tokenizer.eos_token_id
    stream = []
    for ids in tokenizer(texts, add_special_tokens=False)["input_ids"]:
        stream += ids + [eos]
    chunks = [np.array(stream[i : i + seq_len]) for i in range(0, len(stream), seq_len)]
    return [c for c in chunks if len(c) >= 8]


def corrupt_batch(
    chunks: list[np.ndarray],
    cfg: LMConfig,
    sentinels: list[int],
    eos: int,
    pad: int,
    rng: np.random.Generator,
    full_target_frac: float = 0.0,
) -> dict[str, torch.Tensor]:
    """Batch of span-corrupted chunks: input_ids/attention_mask [B, Li], labels [B, Lt] (-100 padding).

    With probability ``full_target_frac`` a chunk is cut to ``cfg.full_target_len`` tokens instead,
    its input has ``noise_density`` of the tokens deleted (no sentinels) and its target is the whole
    cut chunk (denoising reconstruction, BART's token deletion)."""
    pairs = []
    for c in chunks:
        if full_target_frac > 0 and rng.random() < full_target_frac:
            c = c[: cfg.full_target_len]
            kept = c[rng.random(len(c)) >= cfg.noise_density]  # token deletion: no sentinel in the input
            pairs.append((kept.tolist() + [eos], c.tolist() + [eos]))
        else:
            pairs.append(span_corrupt(c, noise_mask(len(c), cfg.noise_density, cfg.mean_span, rng), sentinels, eos))
    li, lt = max(len(p[0]) for p in pairs), max(len(p[1]) for p in pairs)
    inp = torch.full((len(pairs), li), pad, dtype=torch.long)
    lab = torch.full((len(pairs), lt), -100, dtype=torch.long)
    for b, (x, y) in enumerate(pairs):
        inp[b, : len(x)] = torch.tensor(x)
        lab[b, : len(y)] = torch.tensor(y)
    return {"input_ids": inp, "attention_mask": (inp != pad).long(), "labels": lab}


def t5_config(cfg: LMConfig, tokenizer) -> T5Config:
    """Flan-T5-style (gated-GELU, untied head) config of the embedded LM."""
    return T5Config(
        vocab_size=len(tokenizer),
        d_model=cfg.d_model,
        d_ff=cfg.d_ff,
        d_kv=cfg.d_kv,
        num_layers=cfg.num_layers,
        num_decoder_layers=cfg.num_decoder_layers,
        num_heads=cfg.num_heads,
        dropout_rate=cfg.dropout,
        feed_forward_proj="gated-gelu",
        tie_word_embeddings=False,
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.eos_token_id,
        decoder_start_token_id=tokenizer.pad_token_id,
    )


def warmup_cosine(warmup: int, steps: int):
    """LR multiplier: linear warmup over ``warmup`` steps, then cosine decay to 0 at ``steps``."""

    def f(s: int) -> float:
        if s < warmup:
            return (s + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * min(s - warmup, steps - warmup) / max(steps - warmup, 1)))

    return f


@torch.no_grad()
def heldout_loss(model, batches: list[dict]) -> float:
    """Mean target-token cross-entropy (nats) over fixed held-out batches."""
    model.eval()
    tot, n = 0.0, 0
    for b in batches:
        logits = model(input_ids=b["input_ids"], attention_mask=b["attention_mask"], labels=b["labels"]).logits
        m = b["labels"] != -100
        tot += torch.nn.functional.cross_entropy(logits[m], b["labels"][m], reduction="sum").item()
        n += int(m.sum())
    model.train()
    return tot / max(n, 1)


def unigram_baseline(train_batches: list[dict], heldout_batches: list[dict], vocab: int) -> float:
    """Cross-entropy (nats) of held-out targets under add-one unigram frequencies of training targets."""
    counts = torch.ones(vocab, dtype=torch.float64)
    for b in train_batches:
        y = b["labels"][b["labels"] != -100]
        counts += torch.bincount(y, minlength=vocab).double()
    logp = torch.log(counts / counts.sum())
    ys = torch.cat([b["labels"][b["labels"] != -100] for b in heldout_batches])
    return float(-logp[ys].mean())


def pretrain_lm(root: DatasetRoot, dataset: str, cfg: LMConfig, out: str | Path, log=print) -> dict:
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
    texts, info = train_corpus(root, dataset)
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
    opt = torch.optim.AdamW(trained, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(cfg.warmup, cfg.steps))
    log_path = out / "pretrain_log.jsonl"
    perm, pos = rng.permutation(len(train_chunks)), 0
    metrics = {"heldout_loss": None}
    with open(log_path, "w") as logf:
        bar = tqdm(range(cfg.steps), desc="lm pretrain", unit="step", dynamic_ncols=True)
        for step in bar:
            if pos + bs > len(perm):
                perm, pos = rng.permutation(len(train_chunks)), 0
            idx = perm[pos : pos + bs]
            pos += bs
            batch = corrupt_batch([train_chunks[i] for i in idx], cfg, sent, eos, pad, rng, cfg.full_target_frac)
            loss = model(**batch).loss
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trained, 1.0)
            opt.step()
            sched.step()
            rec = {"step": step + 1, "loss": round(loss.item(), 5), "lr": sched.get_last_lr()[0]}
            if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
                rec["heldout_loss"] = round(heldout_loss(model, held), 5)
                metrics["heldout_loss"] = rec["heldout_loss"]
                bar.set_postfix(loss=f"{loss.item():.3f}", heldout=f"{rec['heldout_loss']:.3f}")
            logf.write(json.dumps(rec) + "\n")
            logf.flush()
    model.eval()
    model.save_pretrained(str(out))
    tokenizer.save_pretrained(str(out))
    metrics = {
        "heldout_loss": metrics["heldout_loss"],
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
