"""``textdreamer world generate`` (write a SYN root) and ``textdreamer world stats`` (measure one)."""

from __future__ import annotations

import argparse
import json
import time

from ..config import load_config
from ..errors import ConfigError
from ..world.generate import SPLITS, generate_world
from ..world.stats import print_stats

# World presets: the project's tiny/cpu/paper; ``large`` is the world's own name for ``paper``.
WORLD_PRESETS = ("tiny", "cpu", "large", "paper")


def register(sub) -> None:
    """Add the ``world`` group to the top-level subparsers."""
    p = sub.add_parser(
        "world",
        help="the embedded synthetic world SYN: generate a dataset root, measure it",
        description="SYN, the embedded synthetic world: procedural houses written in the real formats.",
    )
    wsub = p.add_subparsers(dest="world_command", required=True)
    g = wsub.add_parser(
        "generate",
        help="write a SYN dataset root",
        description="Write a complete SYN dataset root (connectivity, annotations, objects, captions, "
        "rooms.json), deterministically for a seed.",
    )
    g.add_argument("--out", required=True, help="output dataset root folder")
    g.add_argument(
        "--config", default="cpu", choices=WORLD_PRESETS, help="world preset: its size (large = paper = R2R-sized)"
    )
    g.add_argument("--preset", dest="config", choices=WORLD_PRESETS, help=argparse.SUPPRESS)  # deprecated: --config
    g.add_argument("--seed", type=int, default=None, help="generator seed (default: the preset's, 0)")
    g.add_argument("--overwrite", action="store_true", help="replace --out if it exists and is not empty")
    g.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    g.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="world config overrides, e.g. train_houses=8")
    g.set_defaults(func=run_generate)
    s = wsub.add_parser(
        "stats",
        help="print statistics of a SYN root as JSON",
        description="Houses, nodes, degree, edge length, path hops and metres, words per instruction, "
        "and how often the goal landmark is visible from the start, per split.",
    )
    s.add_argument("--root", required=True, help="a SYN dataset root")
    s.set_defaults(func=run_stats)


def world_config(preset: str, overrides: list[str], seed: int | None = None):
    """The WorldConfig of a world preset with ``key=value`` / ``world.key=value`` overrides, validated."""
    if preset not in WORLD_PRESETS:
        raise ConfigError(f"unknown world preset {preset!r} (choose from {', '.join(WORLD_PRESETS)})")
    ovs = []
    for ov in overrides:
        key = ov.split("=", 1)[0]
        if "=" in ov and "." in key and not key.startswith("world."):
            raise ConfigError(f"override {ov!r}: world generate takes world.* keys only")
        ovs.append(ov if "." in key or "=" not in ov else f"world.{ov}")
    cfg = load_config("paper" if preset == "large" else preset, ovs).world
    if seed is not None:
        cfg.seed = seed
    return cfg.validate()


def run_generate(args) -> int:
    cfg = world_config(args.config, args.overrides, args.seed)
    t0 = time.perf_counter()
    out = generate_world(args.out, cfg, overwrite=args.overwrite, progress=args.progress)
    counts = []
    for split in SPLITS:
        with open(out / "annotations" / f"SYN_{split}.json", encoding="utf-8") as f:
            counts.append(sum(len(r["instructions"]) for r in json.load(f)))
    n_houses = cfg.train_houses + cfg.val_unseen_houses + cfg.test_houses
    print(
        f"wrote SYN root {out} (preset {args.config}, seed {cfg.seed}): {n_houses} houses, instructions "
        + "/".join(map(str, counts))
        + f" ({'/'.join(SPLITS)}) in {time.perf_counter() - t0:.1f} s"
    )
    return 0


def run_stats(args) -> int:
    print_stats(args.root)
    return 0
