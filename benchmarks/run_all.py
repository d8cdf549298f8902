"""``make bench``: every benchmark in dependency order, each in its own process (JSON in benchmarks/results/).

1. bench_score and bench_featurize (the real R2R data; skipped without it)
2. bench_world (SYN generation and reference agents)
3. bench_brains (SYN cpu world, LM, labels, both brains and blind twins under benchmarks/work/brains)
4. bench_imagination and ``bench_policy --throughput`` on those brains
5. bench_policy (aggregates the seed runs under runs/bench when they exist; train them with
   ``textdreamer policy train --config cpu train.seed=S --out runs/bench/syn_baseline/seedS`` and the
   ATD runs with ``policy.brains=both`` plus the brain directories)

Hours on 2 cores (featurize ~15 min, brains ~30 min); ``--only NAME ...`` runs a subset.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

BRAINS = "benchmarks/work/brains"


def steps(real_data: bool) -> list[tuple[str, list[str]]]:
    out = [("score", []), ("featurize", [])] if real_data else []
    out += [
        ("world", []),
        ("brains", ["--threads", "1"]),
        ("imagination", ["--brain", f"{BRAINS}/imagination_brain"]),
        (
            "policy",
            [
                "--throughput",
                "--state-brain",
                f"{BRAINS}/state_brain",
                "--imagination-brain",
                f"{BRAINS}/imagination_brain",
            ],
        ),
        ("policy", []),
    ]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=None, help="benchmark names (score, featurize, world, brains, ...)")
    args = ap.parse_args()
    from textdreamer.data.root import real_data_root

    data = real_data_root()
    if data is None:
        print(
            "run_all: no real data ($TEXTDREAMER_DATA or ../shared/data/r2r): skipping score and featurize",
            file=sys.stderr,
        )
    for name, extra in steps(data is not None):
        if args.only and name not in args.only:
            continue
        cmd = [sys.executable, "-m", f"benchmarks.bench_{name}", *extra]
        print("+", " ".join(cmd), flush=True)
        rc = subprocess.call(cmd)
        if rc:
            print(f"run_all: bench_{name} failed with exit {rc}", file=sys.stderr)
            return rc
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
