"""Benchmark of ``textdreamer world generate``: time per preset, statistics, reference agents on SYN.

Each preset (tiny, cpu, large) is generated in a fresh child process (``textdreamer world
generate``; peak RSS from ``resource.getrusage`` of the children) into a temporary folder; both the
generation time the CLI reports and the whole process time (Python and CLI start-up included) are
recorded. The root is then measured with ``world stats``. On the cpu world the three reference
agents (shortest, random, greedy) run on val_seen and val_unseen through ``textdreamer eval
--json``. Targets on 2 cores: cpu under 60 s, large under 10 minutes; shortest SR 100 on every
split; greedy clearly above random and far from shortest. The load average is recorded (other jobs may share the cores).

Run: ``.venv/bin/python -m benchmarks.bench_world`` -> benchmarks/results/world.json
"""

from __future__ import annotations

import json
import os
import platform
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

OUT = Path(__file__).parent / "results" / "world.json"
PRESETS = ("tiny", "cpu", "large")
TARGET_S = {"cpu": 60.0, "large": 600.0}
AGENTS = ("shortest", "random", "greedy")
CLI = [sys.executable, "-m", "textdreamer.cli"]


def _du_mib(path: Path) -> float:
    return round(sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20, 1)


def _run(args: list[str]) -> str:
    return subprocess.run(CLI + args, stdout=subprocess.PIPE, text=True, check=True).stdout


def main() -> None:
    results: dict = {
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count()},
        "presets": {},
    }
    tmp = Path(tempfile.mkdtemp(prefix="bench_world_"))
    try:
        for preset in PRESETS:
            root = tmp / preset
            load_before = os.getloadavg()
            t0 = time.perf_counter()
            line = _run(["world", "generate", "--out", str(root), "--config", preset, "--no-progress"])
            wall = time.perf_counter() - t0
            gen_s = float(
                re.search(r"in ([0-9.]+) s$", line.strip()).group(1)
            )  # generation only, as the CLI reports it
            res = {
                "generate_s": gen_s,
                "process_wall_s": round(wall, 2),
                "load_avg_before": load_before,
                "load_avg_after": os.getloadavg(),
                "peak_rss_children_mib": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, 1),
                "root_mib": _du_mib(root),
            }
            if preset in TARGET_S:
                res["target_s"] = TARGET_S[preset]
                res["within_target"] = wall < TARGET_S[preset]  # process time, CLI start-up included
            res["stats"] = json.loads(_run(["world", "stats", "--root", str(root)]))
            if preset == "cpu":
                res["agents"] = {}
                for split in ("val_seen", "val_unseen"):
                    for agent in AGENTS:
                        t1 = time.perf_counter()
                        out = _run(
                            [
                                "eval",
                                "--root",
                                str(root),
                                "--dataset",
                                "SYN",
                                "--split",
                                split,
                                "--agent",
                                agent,
                                "--json",
                                "--out",
                                str(tmp / f"lb_{split}_{agent}.json"),
                            ]
                        )
                        summary = json.loads(out.strip().splitlines()[-1])
                        summary["wall_s"] = round(time.perf_counter() - t1, 2)
                        res["agents"].setdefault(split, {})[agent] = summary
            results["presets"][preset] = res
            print(f"{preset}: generated in {wall:.1f} s", file=sys.stderr)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
