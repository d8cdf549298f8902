"""``textdreamer plot ...``: figures of houses, episodes, SGCA attention and training curves (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

from ..data.annotations import annotation_file
from ..data.jsonio import read_json
from ..data.root import DatasetRoot
from ..errors import ConfigError, DataError


def register(sub) -> None:
    """Add the ``plot`` group to the top-level subparsers."""
    p = sub.add_parser("plot", help="plot houses and episodes", description="Figures of houses and episodes (PNG).")
    psub = p.add_subparsers(dest="plot_command", required=True)
    h = psub.add_parser(
        "house",
        help="a house graph by floor, rooms, objects, optionally one episode",
        description="Plot a scan's graph per floor with rooms coloured by type, object labels, and "
        "optionally one episode's path with numbered steps and its instruction.",
    )
    h.add_argument("--root", required=True, help="dataset root folder")
    h.add_argument("--scan", default=None, help="scan id (default: the episode's scan)")
    h.add_argument("--out", required=True, help="output PNG file")
    h.add_argument("--instr-id", default=None, help="draw this episode's path and instruction")
    h.add_argument("--dataset", default="SYN", help="annotation set of --instr-id")
    h.add_argument("--split", default="val_unseen", help="split of --instr-id")
    h.set_defaults(func=run_plot_house)
    e = psub.add_parser(
        "episode",
        help="a trained policy's episode: house graph, ground truth, agent path",
        description="Decode one episode with a trained policy run and plot the house graph, the "
        "ground-truth path, the agent's path with step numbers, and the instruction; for an ATD "
        "run also a panel of the brains' state and imagination texts per decision.",
    )
    e.add_argument("--run", required=True, help="policy run directory (its best checkpoint) or a checkpoint directory")
    e.add_argument("--instr-id", required=True, help="the episode")
    e.add_argument("--out", required=True, help="output PNG file")
    e.add_argument("--root", default=None, help="dataset root (default: the run's, from run.json)")
    e.add_argument("--dataset", default=None, help="annotation set (default: the run's)")
    e.add_argument("--split", default="val_unseen", help="split of --instr-id")
    e.set_defaults(func=run_plot_episode)
    a = psub.add_parser(
        "attention",
        help="SGCA attention of an ATD policy at some decision steps (paper Fig. 3)",
        description="Decode one episode with an ATD run (policy.brains=both) and plot its SGCA "
        "attention at decision steps side by side: one matrix per layer and step, rows = state tokens "
        "(with their step), columns = imagination tokens (Q-Former queries q0.. then the prompt tokens, "
        "candidate directions named by what they lead to); titles give the largest row difference.",
    )
    a.add_argument("--run", required=True, help="ATD policy run directory or a checkpoint directory")
    a.add_argument("--root", required=True, help="dataset root folder")
    a.add_argument("--dataset", default="R2R", help="annotation set of --instr-id")
    a.add_argument("--split", default="val_unseen", help="split of --instr-id")
    a.add_argument("--instr-id", required=True, help="the episode")
    a.add_argument("--step", type=int, nargs="+", default=None, help="decision steps (0-based; default: the first 4)")
    a.add_argument("--out", required=True, help="output PNG file")
    a.set_defaults(func=run_plot_attention)
    c = psub.add_parser(
        "curves",
        help="SR and SPL over iterations of several runs (paper Fig. 4)",
        description="Plot SR and SPL of the val events in each run's metrics.jsonl over iterations.",
    )
    c.add_argument("--run", action="append", required=True, help="policy run directory (repeat for several runs)")
    c.add_argument("--label", action="append", default=None, help="legend label per --run (default: run names)")
    c.add_argument("--split", default="val_unseen", help="validation split")
    c.add_argument("--out", required=True, help="output PNG file")
    c.set_defaults(func=run_plot_curves)


def run_plot_house(args) -> int:
    from ..viz.house import plot_house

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


def run_plot_episode(args) -> int:
    from ..viz.episode import plot_episode

    run = Path(args.run)
    run_file = next((d / "run.json" for d in (run, run.parent.parent) if (d / "run.json").is_file()), None)
    info = read_json(run_file) if run_file is not None else {}
    root, dataset = args.root or info.get("root"), args.dataset or info.get("dataset")
    if root is None or dataset is None:
        raise ConfigError(f"{run}: no run.json found: pass --root and --dataset")
    out = plot_episode(DatasetRoot(root), dataset, args.split, run, args.instr_id, args.out)
    print(f"wrote {out}")
    return 0


def run_plot_attention(args) -> int:
    from ..viz.figures import attention_maps, plot_attention

    maps = attention_maps(args.run, args.root, args.dataset, args.split, args.instr_id, args.step)
    print(f"wrote {plot_attention(maps, args.out)}")
    return 0


def run_plot_curves(args) -> int:
    from ..viz.figures import plot_curves

    print(f"wrote {plot_curves(args.run, args.split, args.out, args.label)}")
    return 0
