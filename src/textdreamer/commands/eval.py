"""``textdreamer score``: the reference evaluator on a leaderboard file (registered by textdreamer.cli)."""

from __future__ import annotations

import json

from ..data.root import DatasetRoot
from ..errors import DataError
from ..eval.metrics import METRICS, PERCENT_METRICS
from ..eval.scorer import score_file

DECIMALS = 4  # rounding of the --json output


def register(sub) -> None:
    """Add ``score`` to the top-level subparsers."""
    p = sub.add_parser(
        "score",
        help="score a leaderboard file (TL NE SR OSR SPL nDTW sDTW CLS)",
        description="Score predicted trajectories of a split with the reference metrics (3.0 m threshold).",
    )
    p.add_argument("--root", required=True, help="dataset root folder")
    p.add_argument("--dataset", default="R2R", help="R2R, R4R, REVERIE, REVERIE_v2 or SYN (default R2R)")
    p.add_argument("--split", default="val_unseen", help="split to score (default val_unseen)")
    p.add_argument(
        "--preds", required=True, help='leaderboard JSON: [{"instr_id", "trajectory": [[vp, heading, elevation], ...]}]'
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument(
        "--allow-partial",
        action="store_true",
        help="score only the instr_ids present (warn) instead of failing on missing ones",
    )
    p.set_defaults(func=run_score)


def format_table(summary: dict, title: str) -> str:
    """A readable two-row table of the summary (percent metrics and metres)."""
    units = {k: ("%" if k in PERCENT_METRICS else "m") for k in METRICS}
    head = "  ".join(f"{k + ' (' + units[k] + ')':>9}" for k in METRICS)
    vals = "  ".join(f"{summary[k]:>9.2f}" for k in METRICS)
    return f"{title}: {summary['episodes']} episodes\n{head}\n{vals}"


def summary_json(summary: dict) -> dict:
    """The ``--json`` object: ``TL NE SR OSR SPL nDTW sDTW CLS`` rounded to DECIMALS, then ``episodes``."""
    return {k: round(summary[k], DECIMALS) for k in METRICS} | {"episodes": summary["episodes"]}


def run_score(args) -> int:
    root = DatasetRoot(args.root)
    available = root.datasets()
    if args.split not in available.get(args.dataset, []):
        have = "; ".join(f"{d}: {', '.join(s)}" for d, s in available.items()) or "none"
        raise DataError(
            root.path / "annotations", f"{args.dataset}_{args.split}.json", f"no such annotation file (have {have})"
        )
    summary, _ = score_file(root, args.dataset, args.split, args.preds, allow_partial=args.allow_partial)
    if args.json:
        print(json.dumps(summary_json(summary)))
    else:
        print(format_table(summary, f"{args.dataset} {args.split}"))
    return 0
