"""Tiny trained brains for stage-2 tests (shared by test_atd, test_explain, test_figures).

:func:`build_brains` writes, under ``base``: a tiny root with random features, a tiny LM, both brains
trained a few steps and an embedding cache filled for R2R. :func:`atd_overrides` gives the
``policy.*`` overrides of an ATD (brains=both) policy on them.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

from textdreamer.brains.labels import collect_labels
from textdreamer.cli import main
from textdreamer.config import load_config
from textdreamer.data.root import DatasetRoot
from textdreamer.train.lm_trainer import pretrain_lm
from tinyroot import make_tiny_root, write_random_features

DIM = 16


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Tiny models run fastest on one thread (and leave the other core to other jobs); restored after."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def build_brains(base: Path, brain_extra: tuple[str, ...] = ()) -> tuple[DatasetRoot, Path, dict[str, Path], Path]:
    """(root, lm dir, {kind: brain dir}, cache file); ``brain_extra``: ``brain.*`` overrides of both
    brains; run it with torch at one thread."""
    root = DatasetRoot(make_tiny_root(base / "root"))
    write_random_features(root, DIM)
    for kind in ("state", "imagination"):
        collect_labels(root, "R2R", kind, ["train", "val_seen", "val_unseen"])
    lm = base / "lm"
    pretrain_lm(root, "R2R", load_config("tiny", ["lm.steps=30"]).lm, lm, log=lambda *_: None)
    dirs = {}
    for kind in ("state", "imagination"):
        dirs[kind] = base / f"brain_{kind}"
        assert (
            main(
                [
                    "brain",
                    "train",
                    "--brain",
                    kind,
                    "--root",
                    str(root.path),
                    "--dataset",
                    "R2R",
                    "--lm",
                    str(lm),
                    "--config",
                    "tiny",
                    "--out",
                    str(dirs[kind]),
                    "brain.steps=4",
                    "brain.eval_every=4",
                    *brain_extra,
                ]
            )
            == 0
        )
    cache = base / "cache.h5"
    for kind in ("state", "imagination"):
        assert (
            main(
                [
                    "brain",
                    "cache",
                    "--brain",
                    str(dirs[kind]),
                    "--root",
                    str(root.path),
                    "--dataset",
                    "R2R",
                    "--out",
                    str(cache),
                ]
            )
            == 0
        )
    return root, lm, dirs, cache


def atd_overrides(brains, mode: str = "both") -> list[str]:
    """``policy.*`` overrides of an ATD policy on ``build_brains``' output."""
    _, _, dirs, cache = brains
    return [
        f"policy.brains={mode}",
        f"policy.state_brain={dirs['state']}",
        f"policy.imagination_brain={dirs['imagination']}",
        f"policy.brain_cache={cache}",
    ]


def atd_and_baseline_runs(
    base: Path, *atd_extra: str, brain_extra: tuple[str, ...] = ()
) -> tuple[DatasetRoot, Path, Path]:
    """(root, ATD run, baseline run) on :func:`build_brains`' output, each trained 2 iterations."""
    brains = build_brains(base, brain_extra)
    root = brains[0]
    out = {}
    for name, extra in (("atd", [*atd_overrides(brains), *atd_extra]), ("base", [])):
        out[name] = base / name
        assert (
            main(
                [
                    "policy",
                    "train",
                    "--root",
                    str(root.path),
                    "--dataset",
                    "R2R",
                    "--config",
                    "tiny",
                    "--quiet",
                    "--out",
                    str(out[name]),
                    "train.iterations=2",
                    *extra,
                ]
            )
            == 0
        )
    return root, out["atd"], out["base"]
