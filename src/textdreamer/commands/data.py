"""``textdreamer data check``, ``data featurize`` and ``data make-r4r`` (registered by textdreamer.cli)."""

from __future__ import annotations

import json

from ..data.check import check_root
from ..data.featurize import DENSE_WEIGHT, SOURCES, featurize
from ..data.r4r import DISTANCE_THRESHOLD, R4R_SPLITS, make_r4r
from ..data.root import DatasetRoot


def register(sub) -> None:
    """Add the ``data`` group (``check``, ``featurize``, ``make-r4r``) to the top-level subparsers."""
    p = sub.add_parser("data", help="dataset roots: validate, featurize, build R4R")
    group = p.add_subparsers(dest="data_command", required=True, parser_class=type(p))

    c = group.add_parser(
        "check",
        help="validate a dataset root and print its counts",
        description="Validate graphs, annotations, objects, captions and feature files of a root; "
        "print per-dataset/split counts. Exit 2 with one line on the first problem.",
    )
    c.add_argument("--root", required=True, help="dataset root folder")
    c.add_argument(
        "--features",
        nargs="+",
        metavar="NAME",
        help="feature files to check (name under features/ or a path; default: all of the root's)",
    )
    c.add_argument(
        "--captions",
        action="store_true",
        help="parse and validate every captions file (slower; by default only their presence is checked)",
    )
    c.set_defaults(func=run_check)

    f = group.add_parser(
        "featurize",
        help="MiniLM text features [36, 384] per viewpoint",
        description="Embed each view's captions (R2R-Cap) or visible object names (R2R-Obj) with "
        "frozen all-MiniLM-L6-v2 into features/{source}.hdf5 (float16).",
    )
    f.add_argument("--root", required=True, help="dataset root folder")
    f.add_argument("--source", required=True, choices=SOURCES, help="captions (BLIP + DETR) or objects (REVERIE boxes)")
    f.add_argument("--out", help="output HDF5 file (default: the root's features dir / {source}.hdf5)")
    f.add_argument("--batch-size", type=int, default=256, help="strings per MiniLM batch (default 256)")
    f.add_argument(
        "--dense-weight",
        type=float,
        default=DENSE_WEIGHT,
        help=f"captions: weight of the dense-caption mean against the global caption (default {DENSE_WEIGHT})",
    )
    f.set_defaults(func=run_featurize)

    r = group.add_parser(
        "make-r4r",
        help="build R4R (joined R2R paths) into the work dir's annotations/",
        description="Join R2R paths of a scan whose first ends within --threshold metres (shortest "
        "path) of the second's start, as google-research r4r_generate_data.py; write "
        "annotations/R4R_{split}.json under the root's work dir.",
    )
    r.add_argument("--root", required=True, help="dataset root folder")
    r.add_argument("--splits", nargs="+", choices=R4R_SPLITS, default=list(R4R_SPLITS), help="R2R splits to join")
    r.add_argument(
        "--threshold",
        type=float,
        default=DISTANCE_THRESHOLD,
        help=f"max end-to-start shortest-path distance in metres (default {DISTANCE_THRESHOLD})",
    )
    r.add_argument("--seed", type=int, default=0, help="seed of the --max-per-split subsample (default 0)")
    r.add_argument(
        "--max-per-split",
        type=int,
        default=None,
        metavar="N",
        help="keep a random N of each split's joined paths (default: all)",
    )
    r.set_defaults(func=run_make_r4r)


def run_check(args) -> int:
    check_root(DatasetRoot(args.root), features=args.features, captions=args.captions)
    return 0


def run_featurize(args) -> int:
    stats = featurize(
        DatasetRoot(args.root), args.source, out=args.out, batch_size=args.batch_size, dense_weight=args.dense_weight
    )
    print(json.dumps(stats.to_dict()))
    print(f"wrote {stats.viewpoints} viewpoints ({stats.distinct_strings} distinct strings embedded) to {stats.path}")
    return 0


def run_make_r4r(args) -> int:
    for st in make_r4r(
        DatasetRoot(args.root), args.splits, threshold=args.threshold, seed=args.seed, max_paths=args.max_per_split
    ):
        print(json.dumps(st.to_dict()))
        print(f"wrote {st.paths} paths ({st.instructions} instructions) to {st.file}")
    return 0
