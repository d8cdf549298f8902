"""Stage-2 step speed of this tree against another checkout of the project, side by side (issue #11).

For each source tree (``--trees NAME=PATH ...``, each a checkout whose ``src/`` is put first on
PYTHONPATH) and each thread count (``--threads 1 2``), a fresh child process builds a ``PolicyTrainer``
on ``--root`` (dataset ``--dataset``, preset ``--preset`` plus the tree's overrides), optionally loads the
weights of ``--checkpoint`` (a trained policy: its rollouts are as long as a trained policy's, and the
twin rollouts share work as they do in training), encodes the instructions before timing, then:

* train: 2 warm-up iterations, then ``--iters`` timed ``train_step`` calls (teacher + sampled rollout,
  backward, AdamW), on the batches of the trainer's own seeded sampler;
* eval: greedy decoding (``predict``) of the first ``--eval-episodes`` episodes of val_unseen.

Reported per (tree, threads): seconds per iteration, episodes/s, decisions per iteration and ms per
decision for training; episodes/s for greedy decoding; and the speed-ups of each tree over the first one.
The trees run one after the other on the same machine; the machine's load average is recorded.

Run: ``.venv/bin/python -m benchmarks.bench_step --root ROOT --dataset SYN --trees old=/tmp/old new=.
[--checkpoint CKPT] [--overrides new:policy.dropout=0 ...]`` -> benchmarks/results/step_speed.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

RESULTS = Path(__file__).parent / "results"

CHILD = r"""
import json, sys, time
import torch
from textdreamer.config import load_config
from textdreamer.train.policy_trainer import PolicyTrainer
try:
    from textdreamer.checkpoint import load_weights
except ImportError:  # checkouts before the layering (ca09898)
    from textdreamer.train.checkpoint import load_weights
a = json.loads(sys.argv[1])
cfg = load_config(a["preset"], a["overrides"] + [f"train.threads={a['threads']}", "train.device=cpu"])
tr = PolicyTrainer(cfg, a["root"], a["dataset"], a["out"], progress=False)
if a["checkpoint"]:
    load_weights(a["checkpoint"], tr.model)
tr.texts.add([(e.instr_id, e.instruction) for e in tr.train_eps])
evs = tr.root.episodes(a["dataset"], "val_unseen")[: a["eval_episodes"]]
tr.texts.add([(e.instr_id, e.instruction) for e in evs])
batch = lambda: [tr.train_eps[i] for i in tr.sampler.next(tr.tc.batch_size)]
for _ in range(2):
    tr.train_step(batch())
times, decisions = [], 0.0
for _ in range(a["iters"]):
    t = time.perf_counter()
    s = tr.train_step(batch())
    times.append(time.perf_counter() - t)
    decisions += s["decisions"]
t = time.perf_counter()
tr.predict(evs)
ev = time.perf_counter() - t
total = sum(times)
print(json.dumps({"s_per_iter": total / len(times), "train_episodes_per_s": tr.tc.batch_size * len(times) / total,
                  "decisions_per_iter": decisions / len(times), "ms_per_decision": 1000 * total / decisions,
                  "eval_episodes_per_s": len(evs) / ev, "eval_episodes": len(evs), "threads": torch.get_num_threads(),
                  "cache": tr.brains.stats() if getattr(tr, "brains", None) is not None else None}))
"""


def run_child(tree: Path, args, threads: int, overrides: list[str], checkpoint, out_dir: Path) -> dict:
    spec = {
        "root": str(args.root),
        "dataset": args.dataset,
        "preset": args.preset,
        "overrides": overrides,
        "threads": threads,
        "checkpoint": str(checkpoint or ""),
        "iters": args.iters,
        "eval_episodes": args.eval_episodes,
        "out": str(out_dir),
    }
    env = {
        **os.environ,
        "PYTHONPATH": str(tree / "src"),
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
    }
    proc = subprocess.run([sys.executable, "-c", CHILD, json.dumps(spec)], env=env, capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"bench_step: {tree} (threads {threads}) failed: {proc.stderr.strip().splitlines()[-1]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, required=True)
    p.add_argument("--dataset", default="SYN")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--trees", nargs="+", required=True, help="NAME=PATH of project checkouts (first = reference)")
    p.add_argument("--overrides", nargs="*", default=[], help="NAME:key=value overrides for one tree")
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    p.add_argument(
        "--checkpoint", nargs="*", default=[], help="PATH (every tree) or NAME=PATH: trained weights to load first"
    )
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=128)
    p.add_argument("--work", type=Path, default=Path("/tmp/bench_step"))
    p.add_argument("--out", type=Path, default=RESULTS / "step_speed.json")
    args = p.parse_args(argv)
    trees = dict(t.split("=", 1) for t in args.trees)
    overrides = {name: [] for name in trees}
    for o in args.overrides:
        name, kv = o.split(":", 1)
        overrides[name].append(kv)
    every = [c for c in args.checkpoint if "=" not in c]
    checkpoints = {name: every[0] if every else None for name in trees}
    checkpoints.update(dict(c.split("=", 1) for c in args.checkpoint if "=" in c))
    rows = {}
    for threads in args.threads:
        for name, path in trees.items():
            rows[f"{name}/threads{threads}"] = run_child(
                Path(path).resolve(),
                args,
                threads,
                overrides[name],
                checkpoints[name],
                args.work / f"{name}_t{threads}_{os.getpid()}",
            )
            print(name, threads, rows[f"{name}/threads{threads}"], flush=True)
    ref = next(iter(trees))
    speedup = {
        f"{k}": {
            "train": rows[f"{ref}/threads1"]["s_per_iter"] / v["s_per_iter"],
            "eval": v["eval_episodes_per_s"] / rows[f"{ref}/threads1"]["eval_episodes_per_s"],
        }
        for k, v in rows.items()
    }
    out = {
        "root": str(args.root),
        "dataset": args.dataset,
        "preset": args.preset,
        "trees": trees,
        "overrides": overrides,
        "checkpoints": checkpoints,
        "iters": args.iters,
        "load_average": os.getloadavg(),
        "rows": rows,
        f"speedup_vs_{ref}_threads1": speedup,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(json.dumps(speedup, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
