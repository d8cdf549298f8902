"""``textdreamer eval``: run an agent (reference or trained run directory) on a split, write the
leaderboard file and print the reference scores (test splits: write the submission only)."""

from __future__ import annotations

import json
from pathlib import Path

from ..data.root import DatasetRoot
from ..errors import ConfigError
from ..eval.leaderboard import write_leaderboard
from ..eval.scorer import score
from .eval import format_table, summary_json


def register(sub) -> None:
    """Add ``eval`` to the top-level subparsers."""
    p = sub.add_parser(
        "eval",
        help="run an agent on a split, write its leaderboard file and score it",
        description="Run an agent on a split, write the leaderboard file, score it (test: submission only).",
    )
    p.add_argument("--root", required=True, help="dataset root folder")
    p.add_argument("--dataset", default="R2R", help="annotation set (R2R, R4R, REVERIE, REVERIE_v2, SYN)")
    p.add_argument("--split", required=True, help="train, val_seen, val_unseen or test")
    p.add_argument(
        "--agent", required=True, help="a reference agent (shortest, random, ...) or a trained run directory"
    )
    p.add_argument("--seed", type=int, default=0, help="agent seed")
    p.add_argument("--out", default=None, help="leaderboard file (default runs/eval/{dataset}_{split}_{agent}.json)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--batch-size", type=int, default=64, help="episodes per env batch")
    p.set_defaults(func=run_eval)


def default_out(dataset: str, split: str, agent: str) -> Path:
    label = Path(agent).name if Path(agent).is_dir() else agent
    return Path("runs") / "eval" / f"{dataset}_{split}_{label}.json"


def run_eval(args) -> int:
    from ..agents.base import run_agent
    from ..agents.registry import make_agent

    if args.batch_size < 1:
        raise ConfigError(f"--batch-size must be >= 1, got {args.batch_size}")
    root = DatasetRoot(args.root)
    episodes = root.episodes(args.dataset, args.split)
    if not episodes:
        raise ConfigError(f"{args.dataset} {args.split}: no episodes")
    agent = make_agent(args.agent, root, seed=args.seed)
    trajs = run_agent(agent, root, episodes, batch_size=args.batch_size, desc=f"eval {agent.name} {args.split}")
    out = Path(args.out) if args.out else default_out(args.dataset, args.split, args.agent)
    write_leaderboard(out, trajs)
    if not any(ep.has_goal for ep in episodes):
        if args.json:
            print(json.dumps({"submission": str(out), "episodes": len(trajs)}))
        else:
            print(f"wrote the {args.dataset} {args.split} submission ({len(trajs)} episodes) to {out}")
        return 0
    summary, _ = score(
        root, args.dataset, args.split, {iid: [st[0] for st in t] for iid, t in trajs.items()}, source=str(out)
    )
    if args.json:
        print(json.dumps(summary_json(summary)))
    else:
        print(format_table(summary, f"{args.dataset} {args.split} agent {args.agent} (leaderboard {out})"))
    return 0
