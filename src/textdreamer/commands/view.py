"""``textdreamer view``: an HTML page to step through a trained policy's episodes in a browser."""

from __future__ import annotations

from ..errors import ConfigError


def register(sub) -> None:
    """Add ``view`` to the top-level subparsers."""
    p = sub.add_parser(
        "view",
        help="write one HTML file to step through a trained policy's episodes (offline, no server)",
        description="Trace episodes of a split (or, with --instruction, a typed instruction as explain "
        "does) with a trained policy and write one self-contained HTML file: the house graph with its "
        "rooms, ground truth and agent path, and a step slider (arrow keys too) showing per decision "
        "the scored actions, P(STOP), the instruction part the state brain names, the brains' texts "
        "beside their labels and the SGCA attention.",
    )
    p.add_argument("--run", required=True, help="policy run directory, exported agent or checkpoint directory")
    p.add_argument("--root", required=True, help="dataset root folder")
    p.add_argument("--out", required=True, metavar="FILE.html", help="output HTML file")
    p.add_argument("--dataset", default="R2R", help="annotation set (default R2R)")
    p.add_argument("--split", default="val_unseen", help="split (default val_unseen)")
    p.add_argument("--episodes", type=int, default=3, help="the split's first N episodes (default 3)")
    p.add_argument("--instr-id", action="append", default=None, help="this episode instead (repeat for several)")
    p.add_argument("--scan", default=None, help="with --instruction: scan id")
    p.add_argument("--start", default=None, help="with --instruction: start viewpoint id")
    p.add_argument("--instruction", default=None, help="a typed instruction to trace (as explain does)")
    p.add_argument("--heading", type=float, default=0.0, help="with --instruction: start heading in radians")
    p.add_argument("--max-steps", type=int, default=None, help="with --instruction: decision limit")
    p.set_defaults(func=run_view)


def run_view(args) -> int:
    from ..viz.viewer import view_episodes, view_instruction, write_viewer

    if args.instruction is not None:
        if args.scan is None or args.start is None:
            raise ConfigError("view --instruction: give --scan and --start too")
        views = view_instruction(
            args.run, args.root, args.scan, args.start, args.instruction, args.heading, args.max_steps
        )
    else:
        if args.episodes < 1:
            raise ConfigError(f"view: --episodes must be >= 1, got {args.episodes}")
        views = view_episodes(args.run, args.root, args.dataset, args.split, args.instr_id, args.episodes)
    out = write_viewer(views, args.out, title=f"textdreamer view: {args.run}")
    steps = sum(len(v["steps"]) for v in views)
    print(f"wrote {out} ({len(views)} episode{'s' * (len(views) != 1)}, {steps} decisions)")
    return 0
