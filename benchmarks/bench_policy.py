"""Benchmark of stage 2 on SYN (cpu preset): the baseline policy vs ATD over seeds, against the reference
agents (issues #4 and #6). Trains nothing: it aggregates finished runs.

Default mode. Inputs: a SYN root (``--root``) and ``--runs DIR`` holding ``syn_baseline/seed{S}`` and
``syn_atd/seed{S}``, policy run directories of ``textdreamer policy train --config cpu train.seed=S``
(ATD: plus ``policy.brains=both`` and the brain directories). A run counts when it has finished:
``checkpoints.json`` points at the final checkpoint and the last ``train`` record of ``metrics.jsonl``
is at the ``train.iterations`` of its ``run.json``; unfinished runs are listed with their progress and left out.
Each finished run's best checkpoint is decoded greedily on val_seen and val_unseen and scored with the
reference scorer (``pipeline._evaluate``; scores cached per best checkpoint under ``--runs/eval``,
``ablate._scores``). The reference agents random (seeds 0, 1, 2), greedy and shortest run on the same splits.
Reported per group: mean ± 95% Student-t half-width (``ablate.mean_ci``) of TL NE OSR SR SPL per split
and the per-seed values; per run: training wall time (``elapsed_s`` of the last train record, validations
included), episodes/s, best checkpoint iteration; the ATD - baseline val_unseen SR difference and
whether the two intervals overlap, and its paired per-seed difference; when ``--runs`` also holds
``syn_atd_blind/seed{S}`` (ATD with both brains' blind twins, ``brain.zero_visual``), that control row is
scored too, with the paired ATD - blind-brains and blind-brains - baseline differences; ``beats_greedy``: baseline val_unseen SR CI lower bound > greedy SR.

``--throughput`` mode (issue #6 step cost). For the cpu preset on ``--root``, one thread, in a fresh
child process per variant: a ``PolicyTrainer`` (``train.threads=1``, ``train.device=cpu``) runs
``train_step`` on batches from its own sampler, 3 warm-up iterations then 20 timed ones (the batches'
instructions are encoded before timing). Reported: seconds per iteration (mean, median, per
iteration), episodes/s, peak RSS (``ru_maxrss`` of the child) of the baseline and, given
``--state-brain`` / ``--imagination-brain`` (and optionally ``--brain-cache``), of ATD serving the
brains from the embedding cache (``policy.brain_serve=cache``, with its hit rate) and recomputing
them every step (``policy.brain_serve=recompute``; ``--no-recompute`` skips it), and with ``--brain-tokens P``
of ATD serving from the cache with each brain's states mean-pooled to P tokens (``policy.brain_tokens``);
ratios to the baseline (target: ATD cache <= 1.3x).

Run: ``.venv/bin/python -m benchmarks.bench_policy [--root DIR] [--runs DIR] [--out FILE]``
-> benchmarks/results/policy.json;
``.venv/bin/python -m benchmarks.bench_policy --throughput [--state-brain DIR --imagination-brain DIR
[--brain-cache FILE]] [--out FILE] [key=value ...]`` -> benchmarks/results/policy_throughput.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
DATASET = "SYN"
GROUPS = {"baseline": "syn_baseline", "ATD": "syn_atd"}
# control rows, scored when their folder exists: ATD with the blind twins of both brains (brain.zero_visual)
OPTIONAL_GROUPS = {"ATD_blind_brains": "syn_atd_blind"}
RANDOM_SEEDS = (0, 1, 2)
WARMUP, TIMED = 3, 20
TARGET_RATIO = 1.3


def machine() -> dict:
    import torch

    return {
        "cpu_count": os.cpu_count(),
        "affinity_cores": len(os.sched_getaffinity(0)),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


# ---- default mode: aggregate finished runs ---------------------------------------------------------
def run_status(run_dir: Path) -> dict:
    """``{"finished", "iteration", "iterations", ...}`` of one policy run directory (read-only)."""
    from textdreamer.data.jsonio import read_json

    st = {"run": str(run_dir), "finished": False, "iteration": None, "iterations": None}
    if not (run_dir / "run.json").is_file():
        return st | {"why": "no run.json"}
    run = read_json(run_dir / "run.json")
    st["iterations"] = int(run["config"]["train"]["iterations"])
    last, step_s = None, []
    if (run_dir / "metrics.jsonl").is_file():
        for line in (run_dir / "metrics.jsonl").read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line being written
            if rec.get("event") == "train":
                last = rec
                if "step_s" in rec:
                    step_s.append(rec["step_s"])
    if last is not None:
        st["iteration"] = int(last["iteration"])
    if not (run_dir / "checkpoints.json").is_file():
        return st | {"why": "no checkpoints.json"}
    if last is None or st["iteration"] != st["iterations"]:
        return st | {"why": f"last train record at iteration {st['iteration']} of {st['iterations']}"}
    pointer = read_json(run_dir / "checkpoints.json")
    if pointer.get("last") != f"ckpt/iter_{st['iterations']:07d}":  # final validation + checkpoint still running
        return st | {"why": f"last checkpoint {pointer.get('last')}, not the final one yet"}
    if not pointer.get("best"):
        return st | {"why": "no best checkpoint in checkpoints.json"}
    return st | {
        "finished": True,
        "seed": int(run["config"]["train"]["seed"]),
        "digest": run["digest"],
        "policy_brains": run["config"]["policy"]["brains"],
        "train_wall_s": round(last["elapsed_s"], 1),
        "episodes_per_s": round(last["episodes_per_s"], 3),
        "s_per_iter": round(sum(step_s) / len(step_s), 4) if step_s else None,  # train_step alone
        "best_iteration": pointer.get("best_iteration"),
        "best_metric": pointer.get("best_metric"),
        "best_score": pointer.get("best_score"),
    }


def _split_table(summary: dict) -> dict:
    from textdreamer.pipeline import SPLITS, TABLE_METRICS

    return {s: {m: round(summary[s][m], 3) for m in TABLE_METRICS} for s in SPLITS}


def evaluate_group(root: Path, runs: Path, folder: str) -> dict:
    """Scores of every finished seed run of ``runs/folder``; unfinished ones listed apart."""
    from textdreamer.ablate import _scores, aggregate

    per_seed, seeds, unfinished = {}, {}, []
    for run_dir in sorted((runs / folder).glob("seed*")):
        st = run_status(run_dir)
        if not st["finished"]:
            unfinished.append(st)
            continue
        t0 = time.perf_counter()
        summary, cached = _scores(root, DATASET, run_dir, runs / "eval" / folder, st["seed"], st["digest"])
        per_seed[st["seed"]] = summary
        seeds[str(st["seed"])] = {
            **{
                k: st[k]
                for k in (
                    "run",
                    "policy_brains",
                    "train_wall_s",
                    "episodes_per_s",
                    "s_per_iter",
                    "best_iteration",
                    "best_metric",
                    "best_score",
                )
            },
            "eval_s": round(time.perf_counter() - t0, 1),
            "eval_cached": cached,
            **_split_table(summary),
        }
        took = "cached" if cached else f"{seeds[str(st['seed'])]['eval_s']} s"
        print(f"[{folder} seed{st['seed']}] scored ({took})", file=sys.stderr)
    out = {"folder": str(runs / folder), "n": len(per_seed), "seeds": seeds, "unfinished": unfinished}
    if per_seed:
        out["metrics"] = aggregate(per_seed)
    return out


def evaluate_references(root: Path, work: Path) -> dict:
    """random over RANDOM_SEEDS (aggregated), greedy and shortest (seed 0)."""
    from textdreamer.ablate import aggregate
    from textdreamer.pipeline import _evaluate

    rnd = {
        s: _evaluate(root, DATASET, {"random": "random"}, work / f"random_seed{s}", s, progress=False)["random"]
        for s in RANDOM_SEEDS
    }
    out = {
        "random": {"n": len(rnd), "seeds": {str(s): _split_table(v) for s, v in rnd.items()}, "metrics": aggregate(rnd)}
    }
    for name in ("greedy", "shortest"):
        out[name] = {
            "n": 1,
            "seed": 0,
            **_split_table(_evaluate(root, DATASET, {name: name}, work, 0, progress=False)[name]),
        }
    return out


def _interval(metrics: dict, split: str, m: str) -> tuple[float, float | None]:
    c = metrics[split][m]
    return c["mean"], c["ci95"]


def paired_difference(groups: dict, a: str, b: str) -> dict | None:
    """Per-seed val_unseen SR difference a - b over the seeds both groups finished, mean ± 95% half-width.

    Seed s of every group draws the same batches in the same order, so the difference is paired."""
    from textdreamer.ablate import mean_ci

    sa, sb = groups[a]["seeds"], groups[b]["seeds"]
    common = sorted(set(sa) & set(sb), key=int)
    if len(common) < 2:
        return None
    diffs = [round(sa[k]["val_unseen"]["SR"] - sb[k]["val_unseen"]["SR"], 3) for k in common]
    md, hd = mean_ci(diffs)
    return {
        "seeds": [int(k) for k in common],
        "diffs": diffs,
        "mean": round(md, 3),
        "ci95": round(hd, 3),
        "excludes_zero": bool(md - hd > 0 or md + hd < 0),
    }


def compare(groups: dict, refs: dict) -> dict:
    """ATD - baseline val_unseen SR (and whether the 95% intervals overlap); baseline vs greedy."""
    out = {}
    base, atd = groups["baseline"].get("metrics"), groups["ATD"].get("metrics")
    if base and atd:
        (mb, hb), (ma, ha) = _interval(base, "val_unseen", "SR"), _interval(atd, "val_unseen", "SR")
        overlap = None if hb is None or ha is None else bool(ma - ha <= mb + hb and mb - hb <= ma + ha)
        out["atd_minus_baseline_val_unseen_SR"] = {
            "diff": round(ma - mb, 3),
            "baseline": [mb, hb],
            "ATD": [ma, ha],
            "intervals_overlap": overlap,
            "n": [groups["baseline"]["n"], groups["ATD"]["n"]],
        }
        paired = paired_difference(groups, "ATD", "baseline")
        if paired:
            out["paired_val_unseen_SR_difference"] = paired
    if groups.get("ATD_blind_brains", {}).get("metrics") and atd:
        # same batches, policy and injection; only the brains' view of the panorama differs
        out["ATD_minus_ATD_blind_brains_paired_SR"] = paired_difference(groups, "ATD", "ATD_blind_brains")
        out["ATD_blind_brains_minus_baseline_paired_SR"] = paired_difference(groups, "ATD_blind_brains", "baseline")
    if base:
        mb, hb = _interval(base, "val_unseen", "SR")
        greedy = refs["greedy"]["val_unseen"]["SR"]
        out["beats_greedy"] = None if hb is None else bool(mb - hb > greedy)
        out["baseline_val_unseen_SR_ci_low"] = None if hb is None else round(mb - hb, 3)
        out["greedy_val_unseen_SR"] = greedy
    return out


def bench_runs(args) -> dict:
    from textdreamer.data.root import DatasetRoot

    root, runs = Path(args.root), Path(args.runs)
    DatasetRoot(root)  # fail early on a bad root
    t0 = time.perf_counter()
    groups = {g: evaluate_group(root, runs, folder) for g, folder in GROUPS.items()}
    groups |= {
        g: evaluate_group(root, runs, folder) for g, folder in OPTIONAL_GROUPS.items() if (runs / folder).is_dir()
    }
    t1 = time.perf_counter()
    refs = evaluate_references(root, runs / "eval" / "references")
    t2 = time.perf_counter()
    return {
        "what": "SYN cpu: baseline vs ATD policies (best checkpoints, greedy decoding, reference scorer) "
        "over seeds, and the reference agents; mean ± 95% Student-t half-width",
        "root": str(root),
        "runs": str(runs),
        "dataset": DATASET,
        "groups": groups,
        "references": refs,
        "comparison": compare(groups, refs),
        "eval_wall_s": {"policies": round(t1 - t0, 1), "references": round(t2 - t1, 1)},
    }


# ---- --throughput mode ---------------------------------------------------------------------------
def variants(args) -> dict[str, list[str]]:
    """{name: policy overrides} of the variants to time."""
    out = {"baseline": []}
    if args.state_brain or args.imagination_brain:
        if not (args.state_brain and args.imagination_brain):
            sys.exit("--throughput with brains needs both --state-brain and --imagination-brain")
        atd = [
            "policy.brains=both",
            f"policy.state_brain={args.state_brain}",
            f"policy.imagination_brain={args.imagination_brain}",
        ]
        if args.brain_cache:
            atd.append(f"policy.brain_cache={args.brain_cache}")
        out["ATD_cache"] = atd + ["policy.brain_serve=cache"]
        if args.brain_tokens:
            out[f"ATD_cache_pooled{args.brain_tokens}"] = out["ATD_cache"] + [
                f"policy.brain_tokens={args.brain_tokens}"
            ]
        if not args.no_recompute:
            out["ATD_recompute"] = atd + ["policy.brain_serve=recompute"]
    return out


def throughput_child(root: str, warmup: int, timed: int, overrides: list[str]) -> dict:
    """Time ``warmup`` + ``timed`` train_steps of a fresh PolicyTrainer (this process); one JSON object."""
    import torch

    torch.set_num_threads(1)
    from textdreamer.config import load_config
    from textdreamer.train.policy_trainer import PolicyTrainer

    cfg = load_config("cpu", ["train.threads=1", "train.device=cpu", *overrides])
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        tr = PolicyTrainer(cfg, root, DATASET, Path(tmp) / "run", progress=False)
        setup_s = time.perf_counter() - t0
        batches = [[tr.train_eps[i] for i in tr.sampler.next(cfg.train.batch_size)] for _ in range(warmup + timed)]
        t0 = time.perf_counter()
        tr.texts.add([(ep.instr_id, ep.instruction) for b in batches for ep in b])  # not part of a step
        encode_s = time.perf_counter() - t0
        times, hits0 = [], None
        for k, batch in enumerate(batches):
            if k == warmup and tr.brains is not None:
                hits0 = tr.brains.stats()
            t0 = time.perf_counter()
            tr.train_step(batch)
            if k >= warmup:
                times.append(time.perf_counter() - t0)
        out = {
            "overrides": overrides,
            "policy_brains": cfg.policy.brains,
            "brain_serve": cfg.policy.brain_serve,
            "batch_size": cfg.train.batch_size,
            "warmup_iterations": warmup,
            "timed_iterations": timed,
            "s_per_iter_mean": round(statistics.mean(times), 4),
            "s_per_iter_median": round(statistics.median(times), 4),
            "s_per_iter": [round(t, 4) for t in times],
            "episodes_per_s": round(cfg.train.batch_size * len(times) / sum(times), 3),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "setup_s": round(setup_s, 2),
            "instruction_encode_s": round(encode_s, 2),
            "params": sum(p.numel() for p in tr.model.parameters()),
            "torch_threads": torch.get_num_threads(),
        }
        if tr.brains is not None and tr.brains.caches:
            total = tr.brains.stats()
            timed = {}
            for kind, s in total.items():
                h, m = s["hits"] - hits0[kind]["hits"], s["misses"] - hits0[kind]["misses"]
                timed[kind] = {"hits": h, "misses": m, "hit_rate": h / (h + m) if h + m else None}
            out["cache_stats_all_iterations"], out["cache_stats_timed_iterations"] = total, timed
            out["brain_cache_files"] = {k: str(c.path) for k, c in tr.brains.caches.items()}
        if tr.brains is not None:
            tr.brains.close()
    return out


def bench_throughput(args) -> dict:
    res = {}
    for name, ovs in variants(args).items():
        print(f"[throughput] {name} ...", file=sys.stderr)
        cmd = [
            sys.executable,
            "-m",
            "benchmarks.bench_policy",
            "--child",
            args.root,
            str(args.warmup),
            str(args.iters),
            *ovs,
            *args.overrides,
        ]
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).parents[1], env=env)
        if p.returncode:
            sys.exit(f"throughput child {name} failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
        res[name] = json.loads(p.stdout.strip().splitlines()[-1])
        print(f"[throughput] {name}: {res[name]['s_per_iter_mean']} s/it", file=sys.stderr)
    base = res["baseline"]["s_per_iter_mean"]
    ratios = {f"{k}_over_baseline": round(v["s_per_iter_mean"] / base, 3) for k, v in res.items() if k != "baseline"}
    out = {
        "what": f"policy training step cost, cpu preset on {args.root}, one thread, {args.warmup} warm-up + {args.iters} "
        "timed train_step iterations per variant in a fresh process",
        "root": args.root,
        "dataset": DATASET,
        "extra_overrides": args.overrides,
        "variants": res,
        "ratios_mean_s_per_iter": ratios,
    }
    if "ATD_cache_over_baseline" in ratios:
        out["target_atd_cache_ratio"] = TARGET_RATIO
        out["meets_target"] = ratios["ATD_cache_over_baseline"] <= TARGET_RATIO
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="benchmarks/work/brains/syn", help="SYN dataset root (cpu world)")
    ap.add_argument("--runs", default="runs/bench", help="folder holding syn_baseline/seedS and syn_atd/seedS")
    ap.add_argument("--throughput", action="store_true", help="time PolicyTrainer.train_step instead")
    ap.add_argument("--state-brain", default=None, help="--throughput: trained state brain directory")
    ap.add_argument("--imagination-brain", default=None, help="--throughput: trained imagination brain directory")
    ap.add_argument(
        "--brain-cache", default=None, help="--throughput: embedding cache file (default: each brain's cache.h5)"
    )
    ap.add_argument(
        "--brain-tokens",
        type=int,
        default=0,
        help="--throughput: also time ATD with each brain's states pooled to this many tokens",
    )
    ap.add_argument("--no-recompute", action="store_true", help="--throughput: skip the recompute variant")
    ap.add_argument("--warmup", type=int, default=WARMUP, help="--throughput: untimed iterations first")
    ap.add_argument("--iters", type=int, default=TIMED, help="--throughput: timed iterations")
    ap.add_argument("--out", default=None, help="result JSON (default: benchmarks/results/policy[_throughput].json)")
    ap.add_argument("overrides", nargs="*", metavar="key=value", help="--throughput: extra config overrides")
    args = ap.parse_args()
    if args.overrides and not args.throughput:
        ap.error("config overrides only apply with --throughput")
    import torch

    torch.set_num_threads(1)
    load = {"start": os.getloadavg()}
    t0 = time.perf_counter()
    report = bench_throughput(args) if args.throughput else bench_runs(args)
    report = {
        "benchmark": "policy throughput" if args.throughput else "policy baseline vs ATD",
        **report,
        "wall_s": round(time.perf_counter() - t0, 1),
        "machine": machine(),
        "load_avg": {**load, "end": os.getloadavg()},
    }
    out = Path(args.out) if args.out else RESULTS / ("policy_throughput.json" if args.throughput else "policy.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    if len(sys.argv) >= 5 and sys.argv[1] == "--child":
        print(json.dumps(throughput_child(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5:])))
    else:
        main()
