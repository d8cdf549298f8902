"""Embedded LM: the corpus and objective of the small T5 pretrained in-project with span corruption on
train-split text only (the training run: :func:`textdreamer.train.lm_trainer.pretrain_lm`).

Corpus (:func:`train_corpus`): the instructions of ``{DS}_train.json`` and the per-view captions
(BLIP global captions and dense captions) of the viewpoints of the scans that the train split uses;
with ``lm.corpus_labels`` also the brains' prompts and the train split's label texts
(:func:`label_texts`: "done: ...; now: ...; next landmark: ...", "left: a kitchen ..."), the answer
format the brains must write through the frozen decoder (a pretrained LLM knows such words; the
world's text does not). No val/test instruction or label is read, and no caption of a scan outside
the train split.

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

import numpy as np
import torch
from transformers import T5Config

from ..brain_config import LMConfig
from ..data.root import DatasetRoot
from ..errors import DataError
from .brain import BRAINS
from .labels import labels_path, read_labels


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


def prompt_texts() -> list[str]:
    """The brains' prompts (each brain's system prompt + task prompt), as the LM encoder reads them."""
    return [f"{cls.system_prompt} {cls.task_prompt}" for cls in BRAINS.values()]


def label_texts(root: DatasetRoot, dataset: str) -> list[str]:
    """The targets of the train split's labels of both brains (``labels/{brain}_train.jsonl``); DataError
    naming the file when one is missing."""
    texts = []
    for kind in BRAINS:
        path = labels_path(root, kind, "train")
        if not path.is_file():
            raise DataError(
                path,
                None,
                "labels file not found: lm.corpus_labels=true puts the train labels' texts in the LM corpus "
                "(run textdreamer labels collect first, or set lm.corpus_labels=false)",
            )
        texts += [r["target"] for r in read_labels(path, dataset)]
    return texts


def train_corpus(root: DatasetRoot, dataset: str, with_labels: bool = False) -> tuple[list[str], dict]:
    """Deduplicated train-split texts (instructions + train-scan captions, with ``with_labels`` also
    :func:`prompt_texts` and :func:`label_texts`) and a summary of their origin."""
    episodes = root.episodes(dataset, "train")
    instructions = [ep.instruction for ep in episodes]
    scans = sorted({ep.scan for ep in episodes})
    captions = [c for s in scans for c in caption_texts(root, s)]
    labels = label_texts(root, dataset) if with_labels else []
    prompts = prompt_texts() if with_labels else []
    texts = list(dict.fromkeys(t.strip() for t in instructions + captions + prompts + labels if t.strip()))
    info = {
        "dataset": dataset,
        "split": "train",
        "scans": scans,
        "instructions": len(instructions),
        "captions": len(captions),
        "prompts": len(prompts),
        "label_texts": len(labels),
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
