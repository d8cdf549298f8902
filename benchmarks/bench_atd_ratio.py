"""ATD / baseline stage-2 step cost, interleaved in one process (issue #11: ATD step <= 1.3x the baseline).

One process builds two ``PolicyTrainer`` s on ``--root`` (preset ``--preset``): the baseline and ATD
(``policy.brains=both`` on ``--state-brain`` / ``--imagination-brain``, served from their embedding caches),
loads each one's trained weights (``--baseline-ckpt``, ``--atd-ckpt``: rollouts as long as a trained policy's),
and times ``train_step`` on the *same* seeded batches, alternating baseline and ATD batch by batch, so that
a changing machine load hits both alike. ``--phase bc``: the teacher-forced rollout alone (the BC warm-up:
every brain lookup is a path state, a hit when the cache holds the paths); ``--phase pid``: BC + PID (the
sampled rollout leaves the paths: its misses are encoded by the brains). Reported: seconds per iteration
of each, their ratio, ATD's cache hit rate over the timed and warm-up steps, the machine's load average.
``--fill-hops K``: before timing, both brains' caches are filled ahead (``EmbeddingCache.fill``) for the
episodes of the benchmark's batches, every viewpoint within K hops of their paths at every arrival
heading (what the sampled rollouts can reach); the fill's entries and seconds are reported beside.

Run: ``.venv/bin/python -m benchmarks.bench_atd_ratio --root ROOT --dataset SYN --baseline-ckpt CKPT
--atd-ckpt CKPT --state-brain DIR --imagination-brain DIR --phase bc [key=value ...]``
-> benchmarks/results/atd_step_ratio_{phase}.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from textdreamer.checkpoint import load_weights
from textdreamer.config import load_config
from textdreamer.train.policy_trainer import PolicyTrainer

RESULTS = Path(__file__).parent / "results"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True)
    p.add_argument("--dataset", default="SYN")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--baseline-ckpt", required=True)
    p.add_argument("--atd-ckpt", required=True)
    p.add_argument("--state-brain", required=True)
    p.add_argument("--imagination-brain", required=True)
    p.add_argument("--phase", choices=("bc", "pid"), default="bc")
    p.add_argument("--iters", type=int, default=12, help="timed iterations of each")
    p.add_argument("--fill-hops", type=int, default=-1, help="fill the caches ahead K hops around the batches' paths")
    p.add_argument("--work", type=Path, default=Path("/tmp/bench_atd_ratio"))
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("overrides", nargs="*", metavar="key=value", help="overrides for both (e.g. the ATD run's SGCA)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    common = ["train.threads=1", "train.device=cpu", f"train.bc_warmup_iters={10**6 if args.phase == 'bc' else 0}"]
    atd = [
        "policy.brains=both",
        f"policy.state_brain={args.state_brain}",
        f"policy.imagination_brain={args.imagination_brain}",
        "policy.brain_serve=cache",
    ]
    trainers, batches, fill = {}, [], None
    for name, extra, ckpt in (("baseline", [], args.baseline_ckpt), ("atd", atd, args.atd_ckpt)):
        cfg = load_config(args.preset, [*common, *args.overrides, *extra])
        if name == "atd" and args.fill_hops >= 0:  # before the ATD trainer opens the caches to read
            fill = fill_ahead(args, [ep for b in batches for ep in b], cfg.policy.cache_pool)
        tr = PolicyTrainer(cfg, args.root, args.dataset, args.work / f"{name}_{os.getpid()}", progress=False)
        load_weights(ckpt, tr.model)
        tr.texts.add([(e.instr_id, e.instruction) for e in tr.train_eps])
        trainers[name] = tr
        if name == "baseline":
            batches = [[tr.train_eps[i] for i in tr.sampler.next(tr.tc.batch_size)] for _ in range(args.iters + 2)]
    for tr in trainers.values():  # warm-up: the first two batches
        for b in batches[:2]:
            tr.train_step(b)
    times = {name: [] for name in trainers}
    for b in batches[2:]:
        for name, tr in trainers.items():
            t = time.perf_counter()
            tr.train_step(b)
            times[name].append(time.perf_counter() - t)
    mean = {name: sum(v) / len(v) for name, v in times.items()}
    out = {
        "root": args.root,
        "dataset": args.dataset,
        "preset": args.preset,
        "phase": args.phase,
        "overrides": args.overrides,
        "checkpoints": {"baseline": args.baseline_ckpt, "atd": args.atd_ckpt},
        "timed_iterations": args.iters,
        "s_per_iter": mean,
        "s_per_iter_all": times,
        "atd_over_baseline": mean["atd"] / mean["baseline"],
        "atd_cache": trainers["atd"].brains.stats(),
        "fill_ahead": fill,
        "load_average": os.getloadavg(),
    }
    dest = args.out or RESULTS / f"atd_step_ratio_{args.phase}.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: out[k] for k in ("phase", "s_per_iter", "atd_over_baseline", "atd_cache")}))
    return 0


def fill_ahead(args, episodes: list, pool: int) -> dict:
    """Fill both brains' caches ``args.fill_hops`` hops around the paths of ``episodes``; entries and seconds."""
    from textdreamer.brains.cache import brain_cache_writer
    from textdreamer.data.root import DatasetRoot

    root, out = DatasetRoot(args.root), {"hops": args.fill_hops, "episodes": len({e.instr_id for e in episodes})}
    for kind, brain_dir in (("state", args.state_brain), ("imagination", args.imagination_brain)):
        t = time.perf_counter()
        with brain_cache_writer(brain_dir, root, pool=pool) as c:
            n = c.fill(episodes, k_hops=args.fill_hops, progress=False)
        out[kind] = {"computed": n, "seconds": round(time.perf_counter() - t, 1)}
    return out


if __name__ == "__main__":
    raise SystemExit(main())
