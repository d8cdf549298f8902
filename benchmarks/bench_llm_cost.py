"""What a brain costs on a packaged LLM (or any ``--lm``), per lever, on one CPU thread.

For each setting (``brain.key=value`` overrides of the ``cpu`` preset; the default sweep: the preset, a
short prompt, fewer queries, both) it measures on real R2R instructions and brain labels (the labels file
of ``--labels``; without it, the tiny test texts):
- ``train_step_s``: one optimizer step of ``--batch`` records drawn at random, or in the trainer's runs of
  ``brain.records_per_instruction`` (forward, backward to the Q-Former, AdamW);
- ``encode_ms_per_entry``: ``Brain.encode`` in batches of 32 consecutive records (a cache fill's batches:
  an episode's poses together; what a cache miss costs), with the entry's
  positions and its size in the cache (float16, unpooled and pooled into ``--pool`` segments);
- ``generate_s_per_record``: greedy text of ``--gen-tokens`` tokens, batches of 8.
Random view features; with ``brain.view_captions=true`` every candidate gets a caption of typical length (the cost does not depend on their values).

Run: ``.venv/bin/python -m benchmarks.bench_llm_cost [--lm smollm2] [--labels F.jsonl] [--out F.json]
[--settings "a=1 b=2" ...]`` -> benchmarks/results/llm_brain_cost.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

OUT = Path(__file__).parent / "results" / "llm_brain_cost.json"
TYPICAL_CAPTION = "a living room with a couch and a coffee table"
SETTINGS = (
    "",
    "brain.prompt_first=true",
    "brain.max_prompt_tokens=64",
    "brain.prompt_first=true brain.max_prompt_tokens=64",
    "brain.prompt_first=true brain.records_per_instruction=4",
    "brain.prompt_first=true brain.max_prompt_tokens=64 brain.max_target_tokens=32 brain.num_query_tokens=4",
)


def _records(labels: str | None, n: int) -> list[tuple[str, str, list[str] | None]]:
    """(instruction, target, candidates) of the first ``n`` labels records (or the test texts)."""
    if labels:
        rows = []
        with open(labels) as f:
            for line in f:
                r = json.loads(line)
                rows.append((r["instruction"], r["target"], r.get("candidates")))
                if len(rows) == n:
                    break
        return rows
    from textdreamer.brains.testing import DEFAULT_TEXTS

    return [(DEFAULT_TEXTS[i % 5], DEFAULT_TEXTS[3], None) for i in range(n)]


def measure(lm: str, setting: str, kind: str, records: list, batch: int, pool: int, gen_tokens: int) -> dict:
    import torch

    from textdreamer.brains.backbone import load_backbone
    from textdreamer.brains.brain import BrainInput, make_brain
    from textdreamer.brains.cache import pool_tokens
    from textdreamer.config import load_config

    cfg = load_config("cpu", setting.split()).brain
    t0 = time.perf_counter()
    backbone = load_backbone(lm)
    load_s = time.perf_counter() - t0
    brain = make_brain(kind, backbone, cfg, 384)

    def inp(rows):
        b = len(rows)
        # a labels record's candidates are [neighbour, direction word] pairs
        words = [[c[1] if isinstance(c, list) else c for c in r[2] or ["left", "ahead"]] for r in rows]
        return BrainInput(
            [r[0] for r in rows],
            torch.randn(b, 36, 384),
            torch.randn(b, 36, 4),
            candidates=words if kind == "imagination" or cfg.view_captions else None,
            targets=[r[1] for r in rows],
            # brain.view_captions: a caption of the typical length (R2R-Cap: 9 words) per candidate
            candidate_captions=[[TYPICAL_CAPTION] * len(w) for w in words] if cfg.view_captions else None,
        )

    opt = torch.optim.AdamW([p for p in brain.parameters() if p.requires_grad], lr=1e-4)
    brain.train()
    steps = []
    if cfg.records_per_instruction:  # the trainer's order: runs of records of one instruction
        import numpy as np

        from textdreamer.brains.inputs import Sample
        from textdreamer.train.brain_trainer import _grouped_order, _instruction_groups

        groups = _instruction_groups([Sample(r[0], "", "", 0.0) for r in records])
        shuffled = [records[i] for i in _grouped_order(groups, cfg.records_per_instruction, np.random.default_rng(0))]
    else:
        shuffled = [records[i] for i in torch.randperm(len(records), generator=torch.Generator().manual_seed(0))]
    for k in range(4):  # training draws records at random: few share an instruction
        x = inp(shuffled[k * batch : (k + 1) * batch])
        t = time.perf_counter()
        loss = brain(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps.append(time.perf_counter() - t)
    brain.eval()
    enc, positions = [], []
    with torch.no_grad():
        for k in range(3):  # a cache fill's batches: consecutive records, an episode's poses together
            x = inp(records[k * 32 : (k + 1) * 32])
            t = time.perf_counter()
            hidden, mask = brain.encode(x)
            enc.append((time.perf_counter() - t) / len(x))
            positions += mask.sum(1).tolist()
        pooled = pool_tokens(hidden, mask.bool(), pool)[1].sum(1).float().mean().item()
        t = time.perf_counter()
        x = inp(records[:8])
        texts = brain.generate(x, max_new_tokens=gen_tokens)
        gen = (time.perf_counter() - t) / len(x)
    d = brain.language_projection.out_features
    mean_pos = sum(positions) / len(positions)
    return {
        "setting": setting or "cpu preset",
        "num_queries": brain.num_queries,
        "max_prompt_tokens": cfg.max_prompt_tokens,
        "load_s": round(load_s, 1),
        "train_step_s": round(sorted(steps[1:])[len(steps[1:]) // 2], 3),  # median after the first
        "train_batch": batch,
        "encode_ms_per_entry": round(1000 * sorted(enc)[1], 1),
        "entry_positions_mean": round(mean_pos, 1),
        "entry_kb": round(mean_pos * d * 2 / 1024, 1),
        "entry_kb_pooled": round(pooled * d * 2 / 1024, 1),
        "generate_s_per_record": round(gen, 3),
        "generated_example": texts[0],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lm", default="smollm2")
    ap.add_argument("--kind", default="state", choices=("state", "imagination"))
    ap.add_argument("--labels", default=None, help="a labels JSONL (e.g. ROOT work/labels/state_train.jsonl)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--pool", type=int, default=16)
    ap.add_argument("--gen-tokens", type=int, default=24)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--settings", nargs="*", default=list(SETTINGS))
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    records = _records(args.labels, 96)
    load_before = os.getloadavg()
    rows = []
    for s in args.settings:
        rows.append(measure(args.lm, s, args.kind, records, args.batch, args.pool, args.gen_tokens))
        print(json.dumps(rows[-1]), flush=True)
    out = {
        "command": "python -m benchmarks.bench_llm_cost " + " ".join(argv or []),
        "lm": args.lm,
        "kind": args.kind,
        "labels": args.labels,
        "threads": args.threads,
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} thread(s), shared",
        "load_avg_before": [round(x, 2) for x in load_before],
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
        "rows": rows,
    }
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
