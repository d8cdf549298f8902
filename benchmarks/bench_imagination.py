"""Imagination cost (issue #6): the per-step compute of text imagination (the brain's encoder over its
prompt) against a visual imagination head that predicts the candidates' future view features, side by side.

Text imagination: one trained imagination brain (``--brain DIR``, ``load_brain``; its observer reads the
feature file it was trained on). Per step it sees a batch of B current observations: the (instruction,
viewpoint, heading) of val_unseen episodes along their annotated paths (heading = the last move's).
Timed per batch of B: building the inputs (``Observer.batch``), ``brain.encode`` (Imagine E_t: tokenising
the prompt, Q-Former, frozen T5 encoder) and ``brain.generate`` (greedy imagination text). Its quality
is the brain's best val token accuracy (teacher forced) from its ``state.json``.

Visual imagination head: a 2-layer transformer over the 36 view tokens of the current panorama
(``[f_i ; angle of view i relative to the candidate's heading]``) that predicts the candidate
neighbour's 36 view features (same absolute view order), as a residual on the current views, trained
with a (1 - cosine) loss for ``--head-steps`` steps on every (viewpoint, neighbour) pair of the train
scans, one thread. Quality on every pair of the val_unseen scans: mean per-view cosine of the predicted
36 views and cosine of the mean-pooled prediction, against the trivial baselines copy-the-current-views
and the current panorama mean (per view and pooled). Timed per batch of B candidates: inputs and forward.
The two qualities are different measures (token accuracy of text vs cosine of features): each is
reported against its own trivial baseline, not against each other.

Also an estimate of multiply-adds per sample from parameter counts (2 x parameters x tokens for the
dense layers, attention score products ignored): text = Q-Former over its queries + instruction tokens and
T5 encoder over the prompt; head = its layers over 36 tokens.

Run: ``.venv/bin/python -m benchmarks.bench_imagination [--brain DIR] [--root DIR] [--batch-sizes 1,32]
[--head-steps 400] [--out FILE]`` -> benchmarks/results/imagination.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

OUT = Path(__file__).parent / "results" / "imagination.json"
DATASET = "SYN"


class VisualImaginationHead(nn.Module):
    """Current panorama + candidate direction -> the candidate's 36 view features.

    Input views [B, 36, D], angles [B, 36, 4] (views relative to the candidate heading); output [B, 36, D]
    = views + Linear(Transformer(LayerNorm(W [views ; angles]))).
    """

    def __init__(self, dim: int, hidden: int = 128, layers: int = 2, heads: int = 4):
        super().__init__()
        self.inp = nn.Sequential(nn.Linear(dim + 4, hidden), nn.LayerNorm(hidden))
        self.pos = nn.Parameter(torch.zeros(36, hidden))
        layer = nn.TransformerEncoderLayer(hidden, heads, 2 * hidden, dropout=0.0, batch_first=True, norm_first=True)
        self.body = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.out = nn.Linear(hidden, dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)  # starts as the copy-the-current-views baseline

    def forward(self, views: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
        h = self.body(self.inp(torch.cat([views, angles], -1)) + self.pos)
        return views + self.out(h)


def pairs(root, split: str) -> list[tuple[str, str, str, float]]:
    """(scan, viewpoint, neighbour, heading to the neighbour) of every edge of the split's scans."""
    scans = sorted({ep.scan for ep in root.episodes(DATASET, split)})
    out = []
    for scan in scans:
        g = root.graph(scan)
        for vp in g.viewpoints:
            out += [(scan, vp, nb, g.heading_elevation(vp, nb)[0]) for nb in g.neighbor_ids(vp)]
    return out


def head_tensors(features, items) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """views [N, 36, D], angles [N, 36, 4] (relative to the candidate heading), targets [N, 36, D]."""
    from textdreamer.brains.directions import view_angles

    views = np.stack([features.get(s, vp) for s, vp, _, _ in items])
    angles = np.stack([view_angles(h) for *_, h in items])
    target = np.stack([features.get(s, nb) for s, _, nb, _ in items])
    return torch.from_numpy(views), torch.from_numpy(angles), torch.from_numpy(target)


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(nn.functional.cosine_similarity(a, b, dim=-1, eps=1e-8).mean())


def head_quality(pred: torch.Tensor, views: torch.Tensor, target: torch.Tensor) -> dict:
    """Per-view and pooled cosines of ``pred`` and of the trivial baselines."""
    mean = views.mean(1, keepdim=True).expand_as(views)
    return {
        "per_view_cosine": round(cosine(pred, target), 4),
        "pooled_cosine": round(cosine(pred.mean(1), target.mean(1)), 4),
        "copy_current_views": {
            "per_view_cosine": round(cosine(views, target), 4),
            "pooled_cosine": round(cosine(views.mean(1), target.mean(1)), 4),
        },
        "current_panorama_mean": {
            "per_view_cosine": round(cosine(mean, target), 4),
            "pooled_cosine": round(cosine(views.mean(1), target.mean(1)), 4),
        },
    }


def train_head(features, root, steps: int, batch: int, seed: int) -> tuple[VisualImaginationHead, dict]:
    torch.manual_seed(seed)
    tr_items, va_items = pairs(root, "train"), pairs(root, "val_unseen")
    tv, ta, tt = head_tensors(features, tr_items)
    vv, va, vt = head_tensors(features, va_items)
    head = VisualImaginationHead(features.dim)
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3, weight_decay=0.01)
    rng = np.random.default_rng(seed)
    losses, t0 = [], time.perf_counter()
    head.train()
    for _ in range(steps):
        idx = torch.from_numpy(rng.choice(len(tr_items), size=min(batch, len(tr_items)), replace=False))
        loss = 1 - nn.functional.cosine_similarity(head(tv[idx], ta[idx]), tt[idx], dim=-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss))
    wall = time.perf_counter() - t0
    head.eval()
    with torch.no_grad():
        val = head_quality(torch.cat([head(vv[i : i + 256], va[i : i + 256]) for i in range(0, len(vv), 256)]), vv, vt)
        train_q = head_quality(
            torch.cat([head(tv[i : i + 256], ta[i : i + 256]) for i in range(0, len(tv), 256)]), tv, tt
        )
    return head, {
        "train_pairs": len(tr_items),
        "val_unseen_pairs": len(va_items),
        "steps": steps,
        "batch_size": batch,
        "lr": 1e-3,
        "train_wall_s": round(wall, 1),
        "final_train_loss_mean_last_20": round(float(np.mean(losses[-20:])), 4),
        "val_unseen": val,
        "train": train_q,
        "params": sum(p.numel() for p in head.parameters()),
    }


def queries(root, n_episodes: int) -> list:
    """Brain samples of the val_unseen episodes' annotated path steps."""
    from textdreamer.brains.directions import move_heading
    from textdreamer.brains.inputs import Sample

    out = []
    for ep in root.episodes(DATASET, "val_unseen")[:n_episodes]:
        g = root.graph(ep.scan)
        out += [
            Sample(ep.instruction, ep.scan, vp, move_heading(g, ep.path, t, ep.heading)) for t, vp in enumerate(ep.path)
        ]
    return out


def _timed(fn, reps: int) -> dict:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {"median_s": round(statistics.median(times), 5), "mean_s": round(statistics.mean(times), 5), "reps": reps}


def time_text(brain, obs, samples, b: int, reps: int, gen_reps: int) -> dict:
    batches = [samples[(i * b) % max(1, len(samples) - b) :][:b] for i in range(max(reps, gen_reps))]
    it = iter(range(10**9))

    def nxt():
        return batches[next(it) % len(batches)]

    with torch.no_grad():
        brain.encode(obs.batch(batches[0]))  # warm-up
        built = [obs.batch(x) for x in batches]
        inputs = _timed(lambda: obs.batch(nxt()), reps)
        k = iter(range(10**9))
        encode = _timed(lambda: brain.encode(built[next(k) % len(built)]), reps)
        k = iter(range(10**9))
        gen = _timed(lambda: brain.generate(built[next(k) % len(built)]), gen_reps)
        hidden, mask = brain.encode(built[0])
        _, q_mask = brain._qformer_ids(built[0])
    return {
        "qformer_tokens_per_sample": round(float(q_mask.sum(1).float().mean()) + brain.num_queries, 1),
        "inputs": inputs,
        "encode": encode,
        "generate": gen,
        "encode_tokens_per_sample": round(float(mask.sum(1).float().mean()), 1),
        "encode_output_shape": list(hidden.shape),
        "step_s_inputs_plus_encode": round(inputs["median_s"] + encode["median_s"], 5),
    }


def time_head(head, features, items, b: int, reps: int) -> dict:
    batches = [items[(i * b) % max(1, len(items) - b) :][:b] for i in range(reps)]
    k = iter(range(10**9))
    built = [head_tensors(features, x)[:2] for x in batches]
    with torch.no_grad():
        head(*built[0])  # warm-up
        inputs = _timed(lambda: head_tensors(features, batches[next(k) % len(batches)]), reps)
        k2 = iter(range(10**9))
        fwd = _timed(lambda: head(*built[next(k2) % len(built)]), reps)
    return {
        "inputs": inputs,
        "forward": fwd,
        "step_s_inputs_plus_forward": round(inputs["median_s"] + fwd["median_s"], 5),
    }


def macs_estimate(brain, tokens_lm: float, q_tokens: float, head: VisualImaginationHead) -> dict:
    """2 x parameters x tokens per sample (dense layers; attention products and embeddings left out)."""

    def n(mod):
        return sum(p.numel() for p in mod.parameters())

    enc = brain.lm.get_encoder()
    emb = n(enc.embed_tokens) if getattr(enc, "embed_tokens", None) is not None else 0
    text = 2 * (
        (n(enc) - emb) * tokens_lm
        + (n(brain.qformer) - n(brain.qformer.embeddings)) * q_tokens
        + n(brain.view_proj) * 36
    )
    hd = 2 * n(head) * 36
    return {
        "text_flops_per_sample": int(text),
        "head_flops_per_sample": int(hd),
        "ratio": round(text / hd, 2),
        "tokens_per_sample": {"lm_encoder": tokens_lm, "qformer": q_tokens, "head": 36},
        "note": "rough: 2 x params x tokens (measured mean token counts of the first timed batch)",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--brain", default="benchmarks/work/brains/imagination_brain", help="trained imagination brain dir")
    ap.add_argument("--root", default="benchmarks/work/brains/syn", help="SYN dataset root the brain was trained on")
    ap.add_argument("--batch-sizes", default="1,32", help="comma-separated B (32 = a cpu policy step: 2 x 16 episodes)")
    ap.add_argument("--head-steps", type=int, default=400, help="training steps of the visual head")
    ap.add_argument("--head-batch", type=int, default=64)
    ap.add_argument("--reps", type=int, default=20, help="timed batches per measurement")
    ap.add_argument("--gen-reps", type=int, default=3, help="timed generate batches")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    torch.set_num_threads(1)
    load = {"start": os.getloadavg()}
    t_all = time.perf_counter()
    from textdreamer.brains.inputs import Observer
    from textdreamer.brains.trained import load_brain
    from textdreamer.data.features import FeatureFile
    from textdreamer.data.jsonio import read_json
    from textdreamer.data.root import DatasetRoot

    root = DatasetRoot(args.root)
    brain, meta = load_brain(args.brain)
    if meta["kind"] != "imagination":
        sys.exit(f"{args.brain}: a {meta['kind']} brain, expected an imagination brain")
    features = FeatureFile(meta["features"])
    obs = Observer(root, features)  # preloads the features
    state = read_json(Path(args.brain) / "state.json")
    print("training the visual imagination head ...", file=sys.stderr)
    head, head_info = train_head(features, root, args.head_steps, args.head_batch, args.seed)
    samples = queries(root, 60)
    va_items = pairs(root, "val_unseen")
    rows = {}
    for b in [int(x) for x in args.batch_sizes.split(",")]:
        print(f"timing B={b} ...", file=sys.stderr)
        text = time_text(brain, obs, samples, b, args.reps, args.gen_reps)
        vis = time_head(head, features, va_items, b, args.reps)
        rows[str(b)] = {
            "text_imagination": text,
            "visual_head": vis,
            "ratios": {
                "encode_over_head_forward": round(text["encode"]["median_s"] / vis["forward"]["median_s"], 2),
                "text_step_over_head_step": round(
                    text["step_s_inputs_plus_encode"] / vis["step_s_inputs_plus_forward"], 2
                ),
                "generate_over_head_forward": round(text["generate"]["median_s"] / vis["forward"]["median_s"], 2),
            },
        }
    first = rows[next(iter(rows))]["text_imagination"]
    tokens, q_tokens = first["encode_tokens_per_sample"], first["qformer_tokens_per_sample"]
    report = {
        "benchmark": "imagination cost: text imagination (brain encoder / generate) vs a visual imagination head",
        "root": args.root,
        "brain": args.brain,
        "features": meta["features"],
        "feature_dim": features.dim,
        "threads": torch.get_num_threads(),
        "batch_sizes": [int(x) for x in args.batch_sizes.split(",")],
        "text_brain": {
            "kind": meta["kind"],
            "trained_steps": state["step"],
            "best": {k: state["best"][k] for k in ("step", "val_loss", "val_token_acc")},
            "quality": "teacher-forced val token accuracy of the imagination text (brain's validation records)",
            "trainable_params": sum(p.numel() for p in brain.parameters() if p.requires_grad),
            "params_in_encode": sum(
                p.numel()
                for m in (
                    brain.view_proj,
                    brain.view_norm,
                    brain.qformer,
                    brain.language_projection,
                    brain.lm.get_encoder(),
                )
                for p in m.parameters()
            )
            + brain.query_tokens.numel(),
            "max_new_tokens": brain.generation_tokens,
        },
        "visual_head": {
            **head_info,
            "quality": "cosine of predicted vs true candidate-neighbour view features on "
            "val_unseen scans, with the trivial baselines",
        },
        "per_batch_size": rows,
        "flops_estimate": macs_estimate(brain, tokens, q_tokens, head),
        "wall_s": round(time.perf_counter() - t_all, 1),
        "machine": {
            "cpu_count": os.cpu_count(),
            "affinity_cores": len(os.sched_getaffinity(0)),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "torch": torch.__version__,
        },
        "load_avg": {**load, "end": os.getloadavg()},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
