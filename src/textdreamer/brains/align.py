"""Q-Former alignment before the LM steps (``brain.align_steps``): BLIP-2's first stage, made cheap.

A brain trained through a frozen pretrained LLM costs a forward and backward pass of the whole LM per
step (SmolLM2 on one core: ~20 s a batch of 8), and for hundreds of such steps its Q-Former learns to
say what the instruction alone tells (SYN, step 100: the state brain's ``now`` accuracy equals its blind
twin's). BLIP-2 (Li et al. 2023, Sec. 3.2) first trains the Q-Former without the LLM, so that its queries
already carry what the text needs of the image, then connects it to the LLM. Here that first stage is:

    query summary  z = mean_n H Q'(views, instruction)              [B, d_lm]  H: a linear head of the stage
                   alone (BLIP-2's ITC head), dropped after it; ``brain.align_through_projection``: H = W_p
    target summary t = mean over the target tokens of Embed_LM(token) - mean row of Embed_LM   [U, d_lm]
    loss           InfoNCE(z_b, t): cross-entropy of cos(z_b, t_u) / tau over the U distinct targets of
                   the batch, tau learnable (CLIP's logit scale, not kept after the stage)

Batches of ``brain.align_batch_size`` (64) records are runs of ``brain.align_records_per_instruction``
(8) records of one instruction (the LM stage's ``records_per_instruction`` grouping): the instruction's other poses are the hard negatives, so the
queries must tell the poses apart from the views; records of one instruction with the same target text
share their column. No LM forward: the target summary reads the frozen input embedding table only, so a
step costs the Q-Former's (milliseconds on the cpu preset). The LM stage then starts from this Q-Former
and queries, and a fresh W_p (BLIP-2's second stage). Aligning through W_p itself (the projected queries
near the words of their answer) started the SmolLM2 state brain's LM stage worse: val_seen loss 0.994 /
0.688 at LM steps 50 / 100 against 0.692 / 0.403 without alignment.

With ``brain.soft_words=k`` the last k queries are mixtures of the LM's token embeddings, and
``brain.align_words`` trains them to be the answer's words instead (:func:`word_loss`): per record, the mean
over the distinct tokens t of its target of -log mean_n softmax(W_p Q'_n E^T)[t], a bag of words drawn from
a random soft word (the free queries are left to the LM stage);
still no LM forward (a [B, n, V] product with the embedding table).

The LM stage can keep the same contrast (``brain.rank_weight``, :func:`pose_rank_loss`): beside the target's
token cross-entropy, a sequence-level InfoNCE through the frozen LM, each record's own target against the
other distinct targets of the batch's records of its instruction (``brain.records_per_instruction`` >= 2),
scored by their log-likelihoods: the LM's reading of the queries, not only the queries, must tell the poses
apart. A record's candidates cost one LM pass each.

Measured by ``pose retrieval``: per validation record, the target of its own pose among the distinct
targets of the records of the same instruction (chance: the mean of 1 / their number); a blind twin
(``brain.zero_visual``) can only learn the instruction's most likely pose.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ..brain_config import BrainConfig
from .brain import Brain, BrainInput
from .inputs import Observer, Sample, grouped_order, instruction_groups
from .text import field_text

INIT_TEMPERATURE = 0.07  # CLIP's initial tau
MAX_LOGIT_SCALE = 100.0  # CLIP's clamp of 1 / tau
ALIGN_BATCH = 64  # records per step when brain.align_batch_size is 0
ALIGN_RUN = 8  # records of one instruction in a row when brain.align_records_per_instruction is 0
ALIGN_STREAM = 1_000_003  # the alignment's batch order: a seed stream apart from the LM stage's


class TargetEmbedder:
    """Target summaries from the frozen LM's input embedding table: [U, d_lm] per list of texts."""

    def __init__(self, brain: Brain):
        self.brain = brain
        with torch.no_grad():
            self.table = brain.lm.get_input_embeddings().weight.detach()  # [V, d_lm]
            self.center = self.table.mean(0)  # [d_lm]: the direction every mean of tokens shares

    @torch.no_grad()
    def __call__(self, texts: list[str]) -> torch.Tensor:
        rows = [r[:-1] or r for r in self.brain._target_rows(texts)]  # without </s>
        return torch.stack([self.table[torch.tensor(r)].mean(0) for r in rows]) - self.center


def query_summaries(brain: Brain, inp, head: nn.Module | None = None, soft_only: bool = False) -> torch.Tensor:
    """[B, d_lm] mean over the queries of ``head`` (None: W_p) of the Q-Former's query outputs (``soft_only``:
    over the soft words alone, ``brain.soft_words``'s last k queries, which ``brain.align_words`` aligns)."""
    if soft_only:
        return brain.queries(inp)[:, -brain.num_soft_words :].mean(1)
    return (brain.queries(inp) if head is None else head(brain.qformer_queries(inp))).mean(1)


def align_logits(
    brain: Brain, inp, targets: torch.Tensor, logit_scale: torch.Tensor, head: nn.Module | None = None
) -> torch.Tensor:
    """[B, U] scaled cosine similarities of the batch's query summaries to target summaries [U, d_lm]."""
    z = nn.functional.normalize(query_summaries(brain, inp, head), dim=-1)  # [B, d_lm]
    t = nn.functional.normalize(targets.to(z.device), dim=-1)
    return logit_scale.exp().clamp(max=MAX_LOGIT_SCALE) * z @ t.T


def word_loss(brain: Brain, inp: BrainInput, field: str = "") -> tuple[torch.Tensor, float]:
    """(loss, top-k word recall) of ``brain.align_words``: the mean over the records of -mean over the distinct
    tokens t of its target (without </s>) of log pbar_b(t), pbar_b = mean_n softmax(W_p Q'_n E^T) [B, V] over the
    k soft words (``brain.soft_words``, the last k queries); the recall is the share of those tokens among the |target| most likely of pbar_b. ``field``: the tokens of that
    field of each target alone (:func:`~textdreamer.brains.text.fields`; the whole target where it is absent)."""
    q = brain.language_projection(brain.qformer_queries(inp))[:, -brain.num_soft_words :]  # [B, k, d_lm]
    logp = torch.log_softmax(q @ brain.word_table().T, dim=-1)  # [B, k, V]
    mixed = torch.logsumexp(logp, dim=1) - math.log(q.shape[1])  # [B, V]
    losses, hits, total = [], 0, 0
    for b, row in enumerate(brain._target_rows([field_text(t, field) for t in inp.targets])):
        ids = torch.tensor(sorted(set(row[:-1] or row)), device=mixed.device)
        losses.append(-mixed[b, ids].mean())
        top = mixed[b].detach().topk(len(ids)).indices
        hits += int(torch.isin(ids, top).sum())
        total += len(ids)
    return torch.stack(losses).mean(), hits / max(total, 1)


def _columns(texts: list[str]) -> tuple[list[str], torch.Tensor]:
    """(the distinct texts in first-seen order, [B] the column of each text)."""
    unique = list(dict.fromkeys(texts))
    col = {t: i for i, t in enumerate(unique)}
    return unique, torch.tensor([col[t] for t in texts])


@torch.no_grad()
def pose_retrieval(
    brain: Brain,
    obs: Observer,
    samples: list[Sample],
    embed: TargetEmbedder,
    batch: int,
    head: nn.Module | None = None,
    soft_only: bool = False,
    field: str = "",
) -> dict:
    """Per record, is its own target the closest of the distinct targets of its instruction's records?
    {"pose_acc", "pose_chance" (mean 1 / candidates), "blind_ceiling" (the share of records whose target is
    their instruction's most frequent one: the best a view-blind summary can score), "records" (those of
    instructions with >= 2 distinct targets)}. ``soft_only``: the soft words' summary (:func:`query_summaries`);
    ``field``: each candidate target embedded by that field's words alone (``brain.align_words_field``)."""
    was = brain.training
    brain.eval()
    z = []
    for i in range(0, len(samples), batch):
        q = query_summaries(brain, obs.batch(samples[i : i + batch]), head, soft_only)
        z.append(nn.functional.normalize(q, dim=-1))
    z = torch.cat(z)
    brain.train(was)
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(samples):
        groups.setdefault(s.instruction, []).append(i)
    hits, chance, ceiling, n = 0, 0.0, 0, 0
    for idx in groups.values():
        unique, cols = _columns([samples[i].target for i in idx])
        if len(unique) < 2:
            continue
        t = nn.functional.normalize(embed([field_text(u, field) for u in unique]), dim=-1)
        hits += int(((z[idx] @ t.T).argmax(1) == cols).sum())
        chance += len(idx) / len(unique)
        ceiling += int(cols.bincount().max())
        n += len(idx)
    return {
        "pose_acc": round(hits / max(n, 1), 5),
        "pose_chance": round(chance / max(n, 1), 5),
        "blind_ceiling": round(ceiling / max(n, 1), 5),
        "records": n,
    }


def grouped_batches(samples: list[Sample], k: int, batch: int, seed: int):
    """Endless batches of ``batch`` records in runs of ``k`` records of one instruction, epoch by epoch
    (:func:`~textdreamer.brains.inputs.grouped_order`: every record once an epoch, seeded by (seed, epoch))."""
    groups = instruction_groups(samples)
    epoch = 0
    while True:
        order = grouped_order(groups, k, np.random.default_rng([seed, ALIGN_STREAM, epoch]))
        for j in range(0, len(order) - batch + 1, batch):
            yield [samples[i] for i in order[j : j + batch]]
        epoch += 1


def align_qformer(
    brain: Brain,
    obs: Observer,
    train: list[Sample],
    val: list[Sample],
    cfg: BrainConfig,
    log_metrics: Callable[[dict], None] = lambda rec: None,
) -> dict:
    """``cfg.align_steps`` InfoNCE (``brain.align_words``: :func:`word_loss`) steps on the brain's trainable
    weights (AdamW at ``cfg.lr``, linear warmup over a tenth of the steps, cosine decay); returns {"steps", "loss", "val": pose_retrieval before/after,
    "wall_s"}. Seeded by ``cfg.seed``."""
    torch.manual_seed(cfg.seed)
    embed = TargetEmbedder(brain)
    bs = cfg.align_batch_size or ALIGN_BATCH
    w_p = brain.language_projection
    head = None if cfg.align_through_projection or cfg.align_words else nn.Linear(w_p.in_features, w_p.out_features)
    probe = {"soft_only": cfg.align_words, "field": cfg.align_words_field if cfg.align_words else ""}
    before = pose_retrieval(brain, obs, val, embed, bs, head, **probe)
    logit_scale = nn.Parameter(torch.tensor(math.log(1 / INIT_TEMPERATURE)))
    params = [p for p in brain.parameters() if p.requires_grad] + ([] if head is None else list(head.parameters()))
    opt = torch.optim.AdamW([{"params": params}, {"params": [logit_scale], "weight_decay": 0.0}], lr=cfg.lr)
    warm = max(cfg.align_steps // 10, 1)

    def lr_at(s: int) -> float:
        return min((s + 1) / warm, 0.5 * (1 + math.cos(math.pi * min(s / cfg.align_steps, 1.0))))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    batches = grouped_batches(train, cfg.align_records_per_instruction or ALIGN_RUN, bs, cfg.seed)
    brain.train()
    t0, window, acc = time.time(), [], []
    bar = tqdm(range(cfg.align_steps), desc=f"align {brain.kind}", mininterval=2)
    for s in bar:
        samples = next(batches)
        if cfg.align_words:
            loss, hit = word_loss(brain, obs.batch(samples), cfg.align_words_field)
        else:
            unique, cols = _columns([x.target for x in samples])
            logits = align_logits(brain, obs.batch(samples), embed(unique), logit_scale, head)
            loss = nn.functional.cross_entropy(logits, cols)
            hit = float((logits.argmax(1) == cols).float().mean())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        sched.step()
        window.append(loss.item())
        acc.append(hit)  # InfoNCE: the batch's retrieval accuracy; align_words: the target words' recall
        if (s + 1) % 50 == 0 or s + 1 == cfg.align_steps:
            rec = {"align_step": s + 1, "align_loss": round(float(np.mean(window)), 5)}
            rec["align_batch_acc"] = round(float(np.mean(acc)), 4)
            rec["tau"] = round(1 / min(logit_scale.exp().item(), MAX_LOGIT_SCALE), 4)
            log_metrics(rec)
            bar.set_postfix(loss=f"{rec['align_loss']:.3f}", acc=f"{rec['align_batch_acc']:.2f}")
            window, acc = [], []
    after = pose_retrieval(brain, obs, val, embed, bs, head, **probe)
    result = {"steps": cfg.align_steps, "val_before": before, "val": after, "wall_s": round(time.time() - t0, 1)}
    log_metrics({"align_step": cfg.align_steps, "align_val": after, "align_val_before": before})
    return result


def select_rows(inp: BrainInput, rows: list[int], targets: list[str]) -> BrainInput:
    """The batch's rows ``rows`` (repeats allowed) with ``targets`` as their targets."""
    idx = torch.tensor(rows, dtype=torch.long)
    return BrainInput(
        [inp.instructions[i] for i in rows],
        inp.views[idx],
        inp.angles[idx],
        None if inp.candidates is None else [inp.candidates[i] for i in rows],
        targets,
        None if inp.view_dirs is None else inp.view_dirs[idx],
    )


def pose_rank_loss(brain: Brain, inp: BrainInput) -> dict[str, torch.Tensor]:
    """The LM stage's loss with ``brain.rank_weight`` (one LM pass per record and candidate):
    {"lm": the mean token cross-entropy of the records' own targets (``Brain.forward``'s loss),
    "rank": the mean over records with >= 2 candidates of -log softmax_u(-nll(target_u | record) / |target_u|)
    at its own target, u over the distinct targets of the batch's records of its instruction (0 without such
    records; per token: on summed log-likelihoods the SYN state brain's rank term was 5.9 nats at step 50, its
    gradient norm 57 against the LM loss's 2, and the LM loss stayed at twice the plain run's), "rank_acc":
    the share of those records whose own target scores best}."""
    if inp.targets is None:
        raise ValueError("BrainInput.targets is required for the loss")
    by_instruction: dict[str, list[str]] = {}
    for ins, t in zip(inp.instructions, inp.targets, strict=True):
        by_instruction.setdefault(ins, [])
        if t not in by_instruction[ins]:
            by_instruction[ins].append(t)
    rows, texts, spans = [], [], []
    for b, ins in enumerate(inp.instructions):
        cands = by_instruction[ins]
        spans.append((len(rows), len(cands), cands.index(inp.targets[b])))
        rows += [b] * len(cands)
        texts += cands
    nll = brain.target_nll(select_rows(inp, rows, texts))  # [P]
    per_token = nll / target_lengths(brain, texts)  # [P]
    tokens = sum(len(r) for r in brain._target_rows(inp.targets))
    own = torch.stack([nll[start + k] for start, _, k in spans])
    ranked = [(start, n, k) for start, n, k in spans if n > 1]
    zero = nll.new_zeros(())
    if not ranked:
        return {"lm": own.sum() / tokens, "rank": zero, "rank_acc": zero}
    ce = [nn.functional.cross_entropy(-per_token[s : s + n][None], torch.tensor([k])) for s, n, k in ranked]
    acc = [float(int(per_token[s : s + n].argmin()) == k) for s, n, k in ranked]
    return {"lm": own.sum() / tokens, "rank": torch.stack(ce).mean(), "rank_acc": torch.tensor(float(np.mean(acc)))}


def target_lengths(brain: Brain, texts: list[str]) -> torch.Tensor:
    """[P] the target tokens of each text (</s> included): what :meth:`Brain.target_nll` sums over."""
    return torch.tensor([len(r) for r in brain._target_rows(texts)], dtype=torch.float32)


@torch.no_grad()
def most_likely_targets(
    brain: Brain,
    obs: Observer,
    samples: list[Sample],
    candidates: list[list[str]],
    batch: int = 32,
    progress: bool = False,
) -> list[str]:
    """Per sample, the candidate text of lowest mean target cross-entropy per token (the first on ties; the
    score :func:`pose_rank_loss` trains), in batches of (sample, candidate) pairs (``progress``: a bar)."""
    pairs = [(j, t) for j, cands in enumerate(candidates) for t in cands]
    was = brain.training
    brain.eval()
    nll: list[float] = []
    for i in tqdm(range(0, len(pairs), batch), desc="rank texts", disable=not progress, leave=False):
        part = pairs[i : i + batch]
        texts = [t for _, t in part]
        scores = brain.target_nll(obs.batch([dataclasses.replace(samples[j], target=t) for j, t in part]))
        nll += (scores / target_lengths(brain, texts)).tolist()
    brain.train(was)
    best: dict[int, tuple[float, str]] = {}
    for (j, t), v in zip(pairs, nll, strict=True):
        if j not in best or v < best[j][0]:
            best[j] = (v, t)
    return [best[j][1] for j in range(len(samples))]


def lm_pose_retrieval(brain: Brain, obs: Observer, samples: list[Sample], pool: list[Sample], batch: int) -> dict:
    """:func:`pose_retrieval` through the LM: per record of ``samples`` whose instruction has >= 2 distinct
    targets in ``pool``, is its own target the most likely of them? {"pose_rank_acc", "blind_ceiling",
    "pose_rank_records"}."""
    texts: dict[str, Counter] = {}
    for s in pool:
        texts.setdefault(s.instruction, Counter())[s.target] += 1
    ranked = [s for s in samples if len(texts.get(s.instruction, ())) > 1]
    picks = most_likely_targets(brain, obs, ranked, [list(texts[s.instruction]) for s in ranked], batch)
    hits = [p == s.target for p, s in zip(picks, ranked, strict=True)]
    ceiling = [texts[s.instruction].most_common(1)[0][0] == s.target for s in ranked]
    n = max(len(ranked), 1)
    return {
        "pose_rank_acc": round(sum(hits) / n, 5),
        "blind_ceiling": round(sum(ceiling) / n, 5),
        "pose_rank_records": len(ranked),
    }
