"""Baseline vs ATD at matched iterations, from the validations the trainer logged (metrics.jsonl).

Each run validates every ``train.val_every`` iterations on the full val_seen and val_unseen splits
with the reference scorer; this reads those records, so runs stopped early (or still running) are
compared at the iterations both groups reached, with the same learning-rate schedule.

Run: ``.venv/bin/python -m benchmarks.compare_runs [--runs runs/bench] [--groups syn_baseline syn_atd]``
-> benchmarks/results/compare_runs.json (mean ± 95% Student-t half-width over seeds, per iteration,
split and metric; the ATD - baseline difference of the means and whether the intervals overlap).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from textdreamer.ablate import mean_ci
from textdreamer.train.run_log import val_records

OUT = Path(__file__).parent / "results" / "compare_runs.json"
METRICS = ("TL", "NE", "OSR", "SR", "SPL")
SPLITS = ("val_seen", "val_unseen")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="runs/bench")
    ap.add_argument("--groups", nargs=2, default=["syn_baseline", "syn_atd"], metavar=("BASELINE", "ATD"))
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    groups = {g: {p.name: val_records(p) for p in sorted(Path(args.runs, g).glob("seed*"))} for g in args.groups}
    common = None
    for runs in groups.values():
        for recs in runs.values():
            its = {i for i, r in recs.items() if all(s in r for s in SPLITS)}
            common = its if common is None else common & its
    report = {
        "what": __doc__.splitlines()[0],
        "runs": args.runs,
        "seeds": {g: sorted(r) for g, r in groups.items()},
        "iterations": {},
    }
    base, atd = args.groups
    for it in sorted(common or ()):
        row = {}
        for g, runs in groups.items():
            row[g] = {
                s: {
                    m: dict(
                        zip(("mean", "ci95"), mean_ci([r[it][s][m] for r in runs.values()])),
                        values=[round(r[it][s][m], 3) for r in runs.values()],
                    )
                    for m in METRICS
                }
                for s in SPLITS
            }
        for s in SPLITS:
            for m in ("SR", "SPL"):
                b, a = row[base][s][m], row[atd][s][m]
                if b["ci95"] is not None and a["ci95"] is not None:
                    overlap = not (
                        a["mean"] - a["ci95"] > b["mean"] + b["ci95"] or b["mean"] - b["ci95"] > a["mean"] + a["ci95"]
                    )
                else:
                    overlap = None
                row.setdefault("diff", {}).setdefault(s, {})[m] = {
                    "atd_minus_baseline": a["mean"] - b["mean"],
                    "intervals_overlap": overlap,
                }
        report["iterations"][str(it)] = row
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1))
    for it, row in report["iterations"].items():
        for s in SPLITS:
            b, a, d = row[base][s]["SR"], row[atd][s]["SR"], row["diff"][s]["SR"]
            print(
                f"iter {it} {s}: SR baseline {b['mean']:.1f} ± {b['ci95'] or 0:.1f}  ATD {a['mean']:.1f} ± "
                f"{a['ci95'] or 0:.1f}  diff {d['atd_minus_baseline']:+.1f}  overlap {d['intervals_overlap']}"
            )


if __name__ == "__main__":
    main()
