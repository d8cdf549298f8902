"""``textdreamer plot ...``: figures of houses and episodes (matplotlib, Agg)."""
from __future__ import annotations

from ..errors import ConfigError, DataError


def register(sub) -> None:
    """Add the ``plot`` group to the top-level subparsers."""
    p = sub.add_parser("plot", help="plot houses and episodes", description="Figures of houses and episodes (PNG).")
    psub = p.add_subparsers(dest="plot_command", required=True)
    h = psub.add_parser("house", help="a house graph by floor, rooms, objects, optionally one episode",
                        description="Plot a scan's graph per floor with rooms coloured by type, object labels, and "
                                    "optionally one episode's path with numbered steps and its instruction.")
    h.add_argument("--root", required=True, help="dataset root folder")
    h.add_argument("--scan", default=None, help="scan id (default: the episode's scan)")
    h.add_argument("--out", required=True, help="output PNG file")
    h.add_argument("--instr-id", default=None, help="draw this episode's path and instruction")
    h.add_argument("--dataset", default="SYN", help="annotation set of --instr-id")
    h.add_argument("--split", default="val_unseen", help="split of --instr-id")
    h.set_defaults(func=run_plot_house)


def run_plot_house(args) -> int:
    from ..data.annotations import annotation_file
    from ..data.root import DatasetRoot
    from .house import plot_house

    root = DatasetRoot(args.root)
    episode = None
    if args.instr_id is not None:
        episode = next((e for e in root.episodes(args.dataset, args.split) if e.instr_id == args.instr_id), None)
        if episode is None:
            raise DataError(annotation_file(root.path, args.dataset, args.split), args.instr_id, "no such instr_id")
        if args.scan is not None and args.scan != episode.scan:
            raise ConfigError(f"--scan {args.scan}: instr_id {args.instr_id} is in scan {episode.scan}")
    scan = args.scan or (episode.scan if episode else None)
    if scan is None:
        raise ConfigError("plot house: give --scan or --instr-id")
    out = plot_house(root, scan, args.out, episode)
    print(f"wrote {out}")
    return 0
