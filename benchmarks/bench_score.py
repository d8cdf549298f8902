"""Benchmark of the reference scorer on real R2R val_unseen (2,349 episodes).

Writes shortest-path leaderboard predictions (``graph.shortest_path(start, goal)``) to a temporary file,
then times, in fresh processes (nothing cached): (a) the whole ``textdreamer score --json`` command
(interpreter start, imports, root, annotations, graphs, scoring) and (b) the in-process phases
(root + annotations + graphs load, leaderboard read + validation + metrics). Also reports what nDTW,
SPL and CLS give the shortest-path agent on the val_unseen paths whose annotated path is not a
shortest path. Target: < 10 s for the whole command on 2 cores.

Run: ``.venv/bin/python -m benchmarks.bench_score`` -> benchmarks/results/score.json
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DATASET, SPLIT = "R2R", "val_unseen"
REPEATS = 3
OUT = Path(__file__).parent / "results" / "score.json"


def child(root_path: str, preds: str) -> None:
    """Fresh-process phase timings (textdreamer not yet imported); prints one JSON object."""
    t0 = time.perf_counter()
    from textdreamer.data.root import DatasetRoot
    from textdreamer.eval.scorer import score_file

    t1 = time.perf_counter()
    root = DatasetRoot(root_path)
    for ep in root.episodes(DATASET, SPLIT):  # loads the annotations and every val_unseen graph
        root.graph(ep.scan)
    t2 = time.perf_counter()
    summary, _ = score_file(root, DATASET, SPLIT, preds)
    t3 = time.perf_counter()
    print(
        json.dumps(
            {"import_s": t1 - t0, "load_root_graphs_s": t2 - t1, "read_validate_score_s": t3 - t2, "summary": summary}
        )
    )


def main() -> None:
    from textdreamer.data.root import DatasetRoot, real_data_root
    from textdreamer.eval.leaderboard import headed_trajectory, write_leaderboard
    from textdreamer.eval.scorer import score_file

    root_path = real_data_root()
    if root_path is None:
        sys.exit("real data not found: set TEXTDREAMER_DATA")
    root = DatasetRoot(root_path)
    eps = root.episodes(DATASET, SPLIT)
    preds = {}
    for ep in eps:
        g = root.graph(ep.scan)
        preds[ep.instr_id] = headed_trajectory(g, g.shortest_path(ep.start, ep.goal), ep.heading)
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "shortest_val_unseen.json"
        write_leaderboard(f, preds)
        exe = Path(sys.executable).with_name("textdreamer")
        cli_runs, phases = [], []
        for _ in range(REPEATS):
            t = time.perf_counter()
            res = subprocess.run(
                [
                    str(exe),
                    "score",
                    "--root",
                    str(root_path),
                    "--dataset",
                    DATASET,
                    "--split",
                    SPLIT,
                    "--preds",
                    str(f),
                    "--json",
                ],
                capture_output=True,
                text=True,
                check=True,
            )
            cli_runs.append(time.perf_counter() - t)
            cli_summary = json.loads(res.stdout)
            res = subprocess.run(
                [sys.executable, "-m", "benchmarks.bench_score", "--child", str(root_path), str(f)],
                capture_output=True,
                text=True,
                check=True,
                cwd=Path(__file__).parents[1],
            )
            phases.append(json.loads(res.stdout))
        # the per-episode view for the paths whose annotation is not a shortest path
        _, per = score_file(DatasetRoot(root_path), DATASET, SPLIT, f)
    detours = {}
    for ep in eps:
        g = root.graph(ep.scan)
        ann, best = g.path_length(ep.path), g.distance(ep.start, ep.goal)
        if ann > best + 1e-6:
            d = detours.setdefault(
                ep.path_id,
                {
                    "scan": ep.scan,
                    "instructions": 0,
                    "annotated_m": round(ann, 3),
                    "shortest_m": round(best, 3),
                    "annotated_steps": len(ep.path) - 1,
                    "shortest_steps": len(g.shortest_path(ep.start, ep.goal)) - 1,
                },
            )
            d["instructions"] += 1
            m = per[ep.instr_id]  # identical for the instructions of one path
            d.update(
                nDTW=round(100 * m["nDTW"], 2),
                SPL=round(100 * m["SPL"], 2),
                CLS=round(100 * m["CLS"], 2),
                SR=round(100 * m["SR"], 2),
            )
    result = {
        "what": f"textdreamer score on real {DATASET} {SPLIT}, shortest-path predictions, fresh processes",
        "episodes": len(eps),
        "cli_wall_s": {"runs": [round(x, 3) for x in cli_runs], "median": round(statistics.median(cli_runs), 3)},
        "phases_s": {
            k: round(statistics.median(p[k] for p in phases), 3)
            for k in ("import_s", "load_root_graphs_s", "read_validate_score_s")
        },
        "target_s": 10.0,
        "scores": cli_summary,
        "non_shortest_annotations": {
            "paths": len(detours),
            "instructions": sum(d["instructions"] for d in detours.values()),
            "per_path": detours,
        },
        "machine": {
            "cpu_count": os.cpu_count(),
            "affinity_cores": len(os.sched_getaffinity(0)),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[3])
    else:
        main()
