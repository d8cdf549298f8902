"""Benchmark of ``textdreamer data featurize`` on the real data, both sources (captions, objects).

Each source runs in a fresh child process (so peak RSS, from ``resource.getrusage``, is per source),
writing the real feature files to the root's features dir (``runs/data/r2r/features/`` for the
read-only real root; the policy trains on them). Reports wall time, phase times, distinct-string
counts, peak RSS, torch threads and the load average seen. Other jobs may share the 2 cores, so the
process CPU time (user + sys) is reported too: cpu_s / 2 is about the wall time on 2 idle cores.
Target: captions under 15 minutes on 2 cores.

Run: ``.venv/bin/python -m benchmarks.bench_featurize`` -> benchmarks/results/featurize.json
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

OUT = Path(__file__).parent / "results" / "featurize.json"
SOURCES = ("captions", "objects")
TARGET_S = {"captions": 900.0}


def child(source: str) -> None:
    """Featurize one source in this (fresh) process; print one JSON object on the last stdout line."""
    t0 = time.perf_counter()
    import torch

    from textdreamer.data.features import FeatureFile, root_keys
    from textdreamer.data.featurize import featurize
    from textdreamer.data.root import DatasetRoot, real_data_root
    from textdreamer.data.text_encoder import MiniLMEncoder

    root = DatasetRoot(real_data_root())
    if root.work.resolve() == root.path.resolve():
        sys.exit(f"refusing to write features into the real data root {root.path}: set TEXTDREAMER_WORK")
    stats = featurize(root, source, encoder=MiniLMEncoder(), progress=True)
    wall = time.perf_counter() - t0
    with FeatureFile(stats.path) as ff:  # the written file is complete and well formed
        ff.validate(root_keys(root))
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(
        json.dumps(
            {
                "wall_s": round(wall, 2),
                "cpu_s": round(ru.ru_utime + ru.ru_stime, 2),
                "peak_rss_mib": round(ru.ru_maxrss / 1024, 1),
                "torch_threads": torch.get_num_threads(),
                "file_mib": round(os.path.getsize(stats.path) / 2**20, 1),
                "encode_str_per_s": round(stats.distinct_strings / max(stats.encode_seconds, 1e-9), 1),
                "load_avg_after": os.getloadavg(),
                **stats.to_dict(),
            }
        )
    )


def main() -> None:
    from textdreamer.data.root import real_data_root

    if real_data_root() is None:
        sys.exit("real data not found: set TEXTDREAMER_DATA")
    results = {}
    for source in SOURCES:
        load_before = os.getloadavg()
        proc = subprocess.run(
            [sys.executable, "-m", "benchmarks.bench_featurize", "--child", source],
            stdout=subprocess.PIPE,
            text=True,
            check=True,
        )
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        res["load_avg_before"] = load_before
        if source in TARGET_S:
            res["target_s"] = TARGET_S[source]
        results[source] = res
        print(
            f"{source}: {res['wall_s']} s wall, {res['cpu_s']} s CPU, peak RSS {res['peak_rss_mib']} MiB, "
            f"{res['distinct_strings']} distinct strings -> {res['path']}",
            flush=True,
        )
    out = {
        "what": "textdreamer data featurize on the real data (90 scans, 10,567 viewpoints), fresh process per source",
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "results": results,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        child(sys.argv[2])
    else:
        main()
