"""``textdreamer explain``: a trained policy's decisions (and its brains' texts) on a custom instruction."""

from __future__ import annotations

from ..data.root import DatasetRoot


def register(sub) -> None:
    """Add ``explain`` to the top-level subparsers."""
    p = sub.add_parser(
        "explain",
        help="run a trained policy on a custom instruction and print its steps",
        description="Run a trained policy greedily (as eval does) on a custom instruction from a start "
        "viewpoint and print per step the chosen node or STOP, P(STOP) and, for an ATD run, "
        "the candidate directions, the left brain's state text and the right brain's "
        "imagination text, each beside its label; viewpoints are named by what they are "
        "(room type or caption, then the id's last characters).",
    )
    p.add_argument("--run", required=True, help="policy run directory (its best checkpoint) or a checkpoint directory")
    p.add_argument("--root", required=True, help="dataset root folder")
    p.add_argument("--scan", required=True, help="scan id")
    p.add_argument("--start", required=True, help="start viewpoint id")
    p.add_argument("--instruction", required=True, help="the instruction to follow")
    p.add_argument("--heading", type=float, default=0.0, help="start heading in radians (default 0)")
    p.add_argument("--max-steps", type=int, default=None, help="decision limit (default: the policy's max_steps)")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="also draw the house, the path and the texts")
    p.set_defaults(func=run_explain)


def run_explain(args) -> int:
    from ..agents.explain import explain, format_trace

    root = DatasetRoot(args.root)
    trace = explain(args.run, root, args.scan, args.start, args.instruction, args.heading, args.max_steps)
    for line in format_trace(trace, args.run):
        print(line)
    if args.plot:
        from ..viz.episode import plot_trace

        print(f"wrote {plot_trace(root, trace, args.plot, title=f'explain, {args.run}')}")
    return 0
