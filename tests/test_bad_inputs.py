"""The bad-input sweep: every kind of file a user hands the CLI, damaged in several ways, run through the
real CLI (``textdreamer.cli.main`` in-process; a few as a subprocess, ``python -m textdreamer``, to see no traceback).

An error case must end with exactly one line on stderr (``textdreamer: error: FILE: ...: what``) naming the
file and what is wrong, exit code 2, no traceback, nothing new written under the case's workspace (no
half-written output) and every file there unchanged (hashed before and after). A damaged brain cache or
``checkpoints.json`` is not an error: it is rebuilt (or bypassed) with one warning line and the command
succeeds.

The world (tiny root, random features, labels, a tiny LM, both brains, their cache and a short policy
run) is built once per module; each case copies it into its own workspace, damages one file and runs one
command. ``CASES`` is read by ``benchmarks/bench_bad_inputs.py``, which counts what was tried.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from atdfixture import build_brains, one_torch_thread
from textdreamer.checkpoint import META_FILE, MODEL_FILE, file_sha256, read_pointer
from textdreamer.cli import main
from textdreamer.config import load_config
from textdreamer.train.policy_trainer import PolicyTrainer

CAPS = "captions/langnav/r2r_blip_DETR_vis2text"
RUN_ARGS = ["train.iterations=10", "train.ckpt_every=5", "train.val_every=5", "train.seed=1"]
LOCKS = (".lock",)  # a cache writer's lock file: made on open, kept by design (not a partial output)


# ---- the world, built once --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """``base/``: root (features/rand.hdf5 and labels), lm, brain_state, brain_imagination, cache.h5, run."""
    base = tmp_path_factory.mktemp("world")
    with one_torch_thread():
        build_brains(base)
        root = base / "root"
        PolicyTrainer(load_config("tiny", RUN_ARGS), root, "R2R", base / "run", progress=False).run()
    return base


class Workspace:
    """One case's copy of the world (the LM is shared, read only): paths and the commands' common parts."""

    def __init__(self, world: Path, ws: Path):
        self.world, self.ws = world, ws
        for name in ("root", "brain_state", "brain_imagination", "run"):
            shutil.copytree(world / name, ws / name)
        shutil.copy2(world / "cache.h5", ws / "cache.h5")
        self.root, self.run, self.cache, self.lm = ws / "root", ws / "run", ws / "cache.h5", world / "lm"
        self.brain = {k: ws / f"brain_{k}" for k in ("state", "imagination")}

    def f(self, rel: str) -> Path:
        return self.root / rel

    def check(self, *extra: str) -> list[str]:
        return ["data", "check", "--root", str(self.root), *extra]

    def score(self, preds: Path) -> list[str]:
        return ["score", "--root", str(self.root), "--split", "val_unseen", "--preds", str(preds)]

    def train(self, *extra: str, config: str = "tiny") -> list[str]:
        return [
            "policy", "train", "--root", str(self.root), "--dataset", "R2R", "--config", config, "--quiet",
            "--out", str(self.ws / "new_run"), "train.iterations=1", *extra,
        ]  # fmt: skip

    def eval(self, agent: Path) -> list[str]:
        return [
            "eval", "--root", str(self.root), "--dataset", "R2R", "--split", "val_seen", "--agent", str(agent),
            "--json", "--out", str(self.ws / "eval.json"),
        ]  # fmt: skip

    def brain_train(self) -> list[str]:
        return [
            "brain", "train", "--brain", "state", "--root", str(self.root), "--dataset", "R2R", "--lm", str(self.lm),
            "--config", "tiny", "--out", str(self.ws / "new_brain"), "brain.steps=2", "brain.eval_every=2",
        ]  # fmt: skip

    def brain_cache(self) -> list[str]:
        return [
            "brain", "cache", "--brain", str(self.brain["state"]), "--root", str(self.root), "--dataset", "R2R",
            "--out", str(self.cache),
        ]  # fmt: skip

    def atd(self) -> list[str]:
        return [
            "policy.brains=both",
            f"policy.state_brain={self.brain['state']}",
            f"policy.imagination_brain={self.brain['imagination']}",
            f"policy.brain_cache={self.cache}",
        ]

    def best(self) -> Path:
        return self.run / read_pointer(self.world / "run")["best"]


# ---- ways to damage a file ----------------------------------------------------------------------------
def truncate(f: Path, frac: float = 0.5) -> None:
    f.write_bytes(f.read_bytes()[: int(f.stat().st_size * frac)])


def edit_json(f: Path, fn: Callable) -> None:
    """Change the parsed JSON in place with ``fn`` (its return value ignored) and write it back."""
    data = json.loads(f.read_text())
    fn(data)
    f.write_text(json.dumps(data))


def write_json(f: Path, obj) -> None:
    f.write_text(json.dumps(obj))


def to_dir(f: Path) -> None:
    """A directory where the file was."""
    if f.is_dir():
        shutil.rmtree(f)
    else:
        f.unlink(missing_ok=True)
    f.mkdir()
    (f / "x").write_text("")


def not_utf8(f: Path) -> None:
    f.write_bytes(b"\xff\xfe\x00\x9c binary \x81 bytes\n")


def edit_gz(f: Path, fn: Callable, replace: bool = False) -> None:
    """Change a gzipped JSON file in place with ``fn`` (``replace``: write what ``fn`` returns instead)."""
    data = json.load(gzip.open(f, "rt"))
    new = fn(data)
    with gzip.open(f, "wt") as fh:
        json.dump(new if replace else data, fh)


def edit_lines(f: Path, fn: Callable[[list[str]], list[str]]) -> None:
    f.write_text("".join(fn(f.read_text().splitlines(keepends=True))))


def edit_record(f: Path, line: int, fn: Callable[[dict], None]) -> None:
    def go(lines):
        rec = json.loads(lines[line])
        fn(rec)
        lines[line] = json.dumps(rec) + "\n"
        return lines

    edit_lines(f, go)


def set_key(d: dict, key: str, value):
    d[key] = value


def first(d: dict):
    return d[next(iter(d))]


def edit_features(f: Path, fn: Callable[[h5py.File], None]) -> None:
    with h5py.File(f, "a") as h:
        fn(h)


def nan_features(h: h5py.File) -> None:
    ds = h["scanA_a1"]
    arr = ds[()]
    arr[3, 2] = np.nan
    ds[...] = arr


def string_features(h: h5py.File) -> None:
    del h["scanB_b2"]
    h.create_dataset("scanB_b2", data=np.array([["x"] * 16] * 36, dtype=h5py.string_dtype()))


def resave_weights(ckpt: Path, fn: Callable[[dict], None]) -> None:
    """Change model.safetensors and record its new sha256 in meta.json (a well-formed, wrong checkpoint)."""
    f = ckpt / MODEL_FILE
    tensors = load_file(str(f))
    fn(tensors)
    save_file(tensors, str(f))
    edit_json(ckpt / META_FILE, lambda m: m["sha256"].update({MODEL_FILE: file_sha256(f)}))


def nan_weight(t: dict) -> None:
    k = next(k for k, v in t.items() if v.is_floating_point() and v.numel() > 1)
    t[k] = t[k].clone()
    t[k].view(-1)[0] = float("nan")


def reshape_weight(t: dict) -> None:
    k = next(k for k, v in t.items() if v.ndim == 2)
    t[k] = torch.zeros(t[k].shape[0] + 1, t[k].shape[1])


def flip_last_byte(f: Path) -> None:
    b = bytearray(f.read_bytes())
    b[-1] ^= 0xFF
    f.write_bytes(bytes(b))


def cache_part(w: Workspace, fn: Callable[[h5py.Group], None]) -> None:
    """Damage the first packed part of the state brain's entries in the cache file."""
    with h5py.File(w.cache, "a") as h:
        digest = json.loads((w.brain["state"] / "state.json").read_text())["best"]["digest"]
        fn(h[f"{digest}/@packed/000000"])


def short_offsets(part: h5py.Group) -> None:
    off = part["offsets"][()]
    del part["offsets"]
    part["offsets"] = off[:-2]


def drop_rows(part: h5py.Group) -> None:
    del part["rows"]


def preds_file(w: Workspace, content: str | bytes | None = None) -> Path:
    """A leaderboard file of val_unseen (content: raw text written instead of the shortest paths)."""
    from test_score_cli import shortest_preds
    from textdreamer.eval.leaderboard import write_leaderboard

    f = w.ws / "preds.json"
    if content is None:
        write_leaderboard(f, shortest_preds(w.root))
    elif isinstance(content, bytes):
        f.write_bytes(content)
    else:
        f.write_text(content)
    return f


def yaml_file(w: Workspace, text: str | bytes) -> Path:
    f = w.ws / "my.yaml"
    f.write_bytes(text if isinstance(text, bytes) else text.encode())
    return f


# ---- the cases -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """``run(w)`` damages a file of the workspace and returns the argv; the one stderr line must hold every
    needle. ``warn``: the command succeeds with one warning line. ``proc``: run as a subprocess."""

    kind: str
    name: str
    run: Callable[[Workspace], list[str]]
    needles: tuple[str, ...]
    warn: bool = False
    proc: bool = False
    after: Callable[[Workspace], None] | None = None  # a warning case: what must hold once it ran

    @property
    def id(self) -> str:
        return f"{self.kind}: {self.name}"


def _c(kind, name, run, *needles, warn=False, proc=False, after=None) -> Case:
    return Case(kind, name, run, needles, warn, proc, after)


def same_pointer(w: Workspace) -> None:
    """The rebuilt checkpoints.json (written back) names the checkpoints and best of the original."""
    old, new = (json.loads((d / "checkpoints.json").read_text()) for d in (w.world / "run", w.run))
    keys = ("last", "previous", "best", "best_score", "best_iteration")
    assert {k: new.get(k) for k in keys} == {k: old.get(k) for k in keys}, (old, new)


def resumed_to_15(w: Workspace) -> None:
    ptr = json.loads((w.run / "checkpoints.json").read_text())
    assert (ptr["last"], ptr["previous"]) == ("ckpt/iter_0000015", "ckpt/iter_0000010"), ptr


def cache_rebuilt(w: Workspace) -> None:
    """The writer left a readable cache holding the state brain's entries (as many as the intact one)."""
    digest = json.loads((w.brain["state"] / "state.json").read_text())["best"]["digest"]

    def count(f: Path) -> int:
        with h5py.File(f, "r") as h:
            return sum(len(p["keys"]) for p in h[f"{digest}/@packed"].values() if "keys" in p)

    assert count(w.cache) == count(w.world / "cache.h5") > 0


def _do(*steps):
    """Run the damaging steps (their results ignored), return the argv of the last."""

    def go(w):
        out = None
        for s in steps:
            out = s(w)
        return out

    return go


CONN = "connectivity/scanB_connectivity.json"
ANN = "annotations/R2R_val_seen.json"
BOX = "objects/REVERIE_BBoxes.json"
CAP = f"{CAPS}/scanA.json.gz"
FEAT = "features/rand.hdf5"
LAB = "labels/state_train.jsonl"


def _conn(fn):
    return lambda w: (fn(w.f(CONN)), w.check())[1]


def _ann(fn):
    return lambda w: (fn(w.f(ANN)), w.check())[1]


def _box(fn):
    return lambda w: (fn(w.f(BOX)), w.check())[1]


def _cap(fn):
    return lambda w: (fn(w.f(CAP)), w.check("--captions"))[1]


def _feat(fn, cmd="check"):
    def go(w):
        fn(w.f(FEAT))
        return w.check("--features", "rand") if cmd == "check" else w.train()

    return go


def _lab(fn, cmd="train"):
    def go(w):
        fn(w.f(LAB))
        if cmd == "train":
            return w.brain_train()
        return ["labels", "collect", "--root", str(w.root), "--dataset", "R2R", "--brain", "state", "--split", "train"]

    return go


def _pose(value):
    return lambda f: edit_json(f, lambda d: d[1].update(pose=value))


CASES: list[Case] = [
    # connectivity JSON (data check)
    _c("connectivity", "truncated", _conn(lambda f: truncate(f, 0.3)), "scanB_connectivity.json", "truncated JSON"),
    _c("connectivity", "an object, not a list", _conn(lambda f: write_json(f, {"b0": {}})), "scanB_connectivity.json", "expected a non-empty list"),
    _c("connectivity", "entry without pose", _conn(lambda f: edit_json(f, lambda d: d[0].pop("pose"))), "scanB_connectivity.json", "[0].pose: missing"),
    _c("connectivity", "pose of strings", _conn(_pose(["x"] * 16)), "scanB_connectivity.json", "b1.pose", "numbers"),
    _c("connectivity", "pose with NaN", _conn(_pose([1, 0, 0, math.nan, 0, 1, 0, 2.0, 0, 0, 1, 1.5, 0, 0, 0, 1])), "scanB_connectivity.json", "b1.pose", "finite"),
    _c("connectivity", "pose of 3 numbers", _conn(_pose([0, 0, 0])), "scanB_connectivity.json", "b1.pose: expected 16 numbers, got 3"),
    _c("connectivity", "unobstructed not a list", _conn(lambda f: edit_json(f, lambda d: d[2].update(unobstructed=7))), "scanB_connectivity.json", "b2.unobstructed"),
    _c("connectivity", "image_id not a string", _conn(lambda f: edit_json(f, lambda d: d[0].update(image_id=["b0"]))), "scanB_connectivity.json", "image_id"),
    _c("connectivity", "a directory", _conn(to_dir), "scanB_connectivity.json", "a directory"),
    _c("connectivity", "not UTF-8", _conn(not_utf8), "scanB_connectivity.json", "unreadable"),
    _c("connectivity", "scans.txt not UTF-8", lambda w: (not_utf8(w.f("connectivity/scans.txt")), w.check())[1], "scans.txt", "unreadable"),
    _c("connectivity", "truncated (subprocess)", _conn(lambda f: truncate(f, 0.6)), "scanB_connectivity.json", "truncated JSON", proc=True),
    # annotations JSON (data check, score)
    _c("annotations", "truncated", _ann(truncate), "R2R_val_seen.json", "malformed or truncated JSON"),
    _c("annotations", "an object, not a list", _ann(lambda f: write_json(f, {"path_id": 3})), "R2R_val_seen.json", "expected a list of path records"),
    _c("annotations", "record without scan", _ann(lambda f: edit_json(f, lambda d: d[0].pop("scan"))), "R2R_val_seen.json", "path_id 3.scan: missing"),
    _c("annotations", "heading a string", _ann(lambda f: edit_json(f, lambda d: d[0].update(heading="north"))), "R2R_val_seen.json", "path_id 3.heading", "number"),
    _c("annotations", "heading NaN", _ann(lambda f: edit_json(f, lambda d: d[0].update(heading=math.nan))), "R2R_val_seen.json", "path_id 3.heading", "finite"),
    _c("annotations", "instructions a string", _ann(lambda f: edit_json(f, lambda d: d[0].update(instructions="go"))), "R2R_val_seen.json", "path_id 3.instructions: expected a list of strings"),
    _c("annotations", "empty path", _ann(lambda f: edit_json(f, lambda d: d[0].update(path=[]))), "R2R_val_seen.json", "path_id 3.path: expected a non-empty list"),
    _c("annotations", "path of numbers", _ann(lambda f: edit_json(f, lambda d: d[0].update(path=[1, 2]))), "R2R_val_seen.json", "path_id 3", "viewpoint"),
    _c("annotations", "a directory", _ann(to_dir), "R2R_val_seen.json", "a directory"),
    _c("annotations", "not UTF-8", _ann(not_utf8), "R2R_val_seen.json", "unreadable"),
    _c("annotations", "truncated, read by score", lambda w: (p := preds_file(w), truncate(w.f("annotations/R2R_val_unseen.json")), w.score(p))[2], "R2R_val_unseen.json", "malformed or truncated JSON"),
    # captions .json.gz (data check --captions)
    _c("captions", "truncated gzip", _cap(truncate), "scanA.json.gz", "unreadable"),
    _c("captions", "not gzip", _cap(lambda f: f.write_text('{"a0": {}}')), "scanA.json.gz", "unreadable"),
    _c("captions", "a list, not an object", _cap(lambda f: edit_gz(f, lambda d: [d], replace=True)), "scanA.json.gz", "expected an object keyed by viewpoint"),
    _c("captions", "view without global_cap", _cap(lambda f: edit_gz(f, lambda d: d["a2"]["0"].pop("global_cap"))), "scanA.json.gz", "a2.0.global_cap: missing or not a string"),
    _c("captions", "dense box of 3 numbers", _cap(lambda f: edit_gz(f, lambda d: d["a1"]["0"]["dense_cap"][0].update(coordinates="1 2 3"))), "scanA.json.gz", "a1.0.dense_cap[0]"),
    _c("captions", "confidence not a number", _cap(lambda f: edit_gz(f, lambda d: d["a1"]["3"]["dense_cap"][0].update(confidence="high"))), "scanA.json.gz", "a1.3.dense_cap[0]"),
    _c("captions", "a directory", _cap(to_dir), "scanA.json.gz", "a directory"),
    _c("captions", "valid gzip of non-UTF-8", _cap(lambda f: f.write_bytes(gzip.compress(b"\xff\xfe\x81"))), "scanA.json.gz", "unreadable"),
    # object boxes JSON (data check)
    _c("objects", "truncated", _box(truncate), "REVERIE_BBoxes.json", "truncated JSON"),
    _c("objects", "a list, not an object", _box(lambda f: write_json(f, [1, 2])), "REVERIE_BBoxes.json", "expected an object keyed by"),
    _c("objects", "object without name", _box(lambda f: edit_json(f, lambda d: first(d["scanA_a0"]).pop("name"))), "REVERIE_BBoxes.json", "scanA_a0.", "name: missing or not a string"),
    _c("objects", "view index out of range", _box(lambda f: edit_json(f, lambda d: first(d["scanA_a0"])["visible_pos"].__setitem__(0, 99))), "REVERIE_BBoxes.json", "visible_pos: bad view index 99"),
    _c("objects", "NaN in a box", _box(lambda f: edit_json(f, lambda d: first(d["scanA_a0"])["bbox2d"][0].__setitem__(2, math.nan))), "REVERIE_BBoxes.json", "bbox2d"),
    _c("objects", "entry not an object", _box(lambda f: edit_json(f, lambda d: d.update(scanA_a0=[1]))), "REVERIE_BBoxes.json", "scanA_a0: expected an object"),
    _c("objects", "a directory", _box(to_dir), "REVERIE_BBoxes.json", "a directory"),
    # feature HDF5 (data check --features, policy train)
    _c("features", "not HDF5", _feat(lambda f: f.write_text("not an HDF5 file")), "rand.hdf5", "not a readable HDF5 file"),
    _c("features", "truncated", _feat(truncate), "rand.hdf5", "not a readable HDF5 file"),
    _c("features", "wrong shape", _feat(lambda f: edit_features(f, lambda h: (h.__delitem__("scanB_b1"), h.create_dataset("scanB_b1", data=np.zeros((35, 16)))))), "rand.hdf5", "scanB_b1: expected shape [36, 16], got [35, 16]"),
    _c("features", "missing key", _feat(lambda f: edit_features(f, lambda h: h.__delitem__("scanB_b3"))), "rand.hdf5", "scanB_b3: missing"),
    _c("features", "dim attribute not a number", _feat(lambda f: edit_features(f, lambda h: h.attrs.__setitem__("dim", "sixteen"))), "rand.hdf5", "dim"),
    _c("features", "a directory", _feat(to_dir), "rand.hdf5", "a directory"),
    _c("features", "NaN values (policy train)", _feat(lambda f: edit_features(f, nan_features), "train"), "rand.hdf5", "scanA_a1", "NaN"),
    _c("features", "strings, not numbers (policy train)", _feat(lambda f: edit_features(f, string_features), "train"), "rand.hdf5", "scanB_b2"),
    _c("features", "truncated (policy train)", _feat(truncate, "train"), "rand.hdf5", "not a readable HDF5 file"),
    # labels JSONL (brain train, labels collect)
    _c("labels", "truncated line in the middle", _lab(lambda f: edit_lines(f, lambda ls: [ls[0], ls[1][:20] + "\n", *ls[2:]])), "state_train.jsonl", "line 2: malformed label record"),
    _c("labels", "a list, not a record", _lab(lambda f: edit_lines(f, lambda ls: [ls[0], "[1, 2]\n", *ls[2:]])), "state_train.jsonl", "line 2: malformed label record"),
    _c("labels", "record without target", _lab(lambda f: edit_record(f, 2, lambda r: r.pop("target"))), "state_train.jsonl", "line 3: malformed label record"),
    _c("labels", "heading a string", _lab(lambda f: edit_record(f, 1, lambda r: set_key(r, "heading", "north"))), "state_train.jsonl", "line 2", "heading"),
    _c("labels", "heading NaN", _lab(lambda f: edit_record(f, 1, lambda r: set_key(r, "heading", math.nan))), "state_train.jsonl", "line 2", "heading"),
    _c("labels", "a directory", _lab(to_dir), "state_train.jsonl", "a directory"),
    _c("labels", "not UTF-8", _lab(not_utf8), "state_train.jsonl", "unreadable"),
    _c("labels", "bad middle line, labels collect", _lab(lambda f: edit_lines(f, lambda ls: [ls[0], "{oops\n", *ls[2:]]), "collect"), "state_train.jsonl", "line 2: malformed label record"),
    # predictions / leaderboard JSON (score)
    _c("predictions", "truncated", lambda w: w.score(preds_file(w, '[{"instr_id": "4_0", "trajectory": [["a0", 0, 0]')), "preds.json", "malformed or truncated JSON"),
    _c("predictions", "an object, not a list", lambda w: w.score(preds_file(w, '{"4_0": []}')), "preds.json", "expected a list"),
    _c("predictions", "record without trajectory", lambda w: w.score(preds_file(w, '[{"instr_id": "4_0"}]')), "preds.json", "instr_id 4_0.trajectory: missing"),
    _c("predictions", "NaN heading", lambda w: w.score(preds_file(w, '[{"instr_id": "4_0", "trajectory": [["a0", NaN, 0]]}]')), "preds.json", "instr_id 4_0.trajectory[0]"),
    _c("predictions", "viewpoint not in the scan", lambda w: w.score(preds_file(w, '[{"instr_id": "4_0", "trajectory": [["a0", 0, 0], ["zz", 0, 0]]}]')), "preds.json", "viewpoint zz is not an included viewpoint"),
    _c("predictions", "a directory", lambda w: (to_dir(w.ws / "preds.json"), w.score(w.ws / "preds.json"))[1], "preds.json", "a directory"),
    _c("predictions", "not UTF-8", lambda w: w.score(preds_file(w, b"\xff\xfe[\x81]")), "preds.json", "unreadable"),
    _c("predictions", "missing instr_ids (subprocess)", lambda w: w.score(preds_file(w, '[{"instr_id": "4_0", "trajectory": [["a0", 0, 0]]}]')), "preds.json", "2 of 3 instr_ids", proc=True),
    # config YAML (policy train --config FILE)
    _c("config", "malformed YAML", lambda w: w.train(config=str(yaml_file(w, "train: {iterations: 3\n"))), "my.yaml", "malformed YAML"),
    _c("config", "a list, not a mapping", lambda w: w.train(config=str(yaml_file(w, "- train\n- policy\n"))), "my.yaml", "expected a mapping"),
    _c("config", "unknown key", lambda w: w.train(config=str(yaml_file(w, "train:\n  iterationz: 3\n"))), "my.yaml", "unknown config key 'iterationz'"),
    _c("config", "wrong type", lambda w: w.train(config=str(yaml_file(w, "train:\n  iterations: many\n"))), "my.yaml", "train.iterations", "expected an integer"),
    _c("config", "NaN", lambda w: w.train(config=str(yaml_file(w, "train:\n  lr: .nan\n"))), "my.yaml", "train.lr", "NaN"),
    _c("config", "section not a mapping", lambda w: w.train(config=str(yaml_file(w, "train: 5\n"))), "my.yaml", "expected a mapping"),
    _c("config", "a directory", lambda w: (to_dir(w.ws / "my.yaml"), w.train(config=str(w.ws / "my.yaml")))[1], "my.yaml", "a directory"),
    _c("config", "not UTF-8", lambda w: w.train(config=str(yaml_file(w, b"train:\n  lr: \xff\xfe\n"))), "my.yaml", "unreadable"),
    _c("config", "malformed YAML, run (subprocess)", lambda w: ["run", "--config", str(yaml_file(w, "train: [1, 2\n")), "--out", str(w.ws / "new_run")], "my.yaml", "malformed YAML", proc=True),
    # key=value overrides (policy train)
    _c("overrides", "value of the wrong type", lambda w: w.train("train.iterations=abc"), "override train.iterations", "expected an integer"),
    _c("overrides", "unknown section", lambda w: w.train("nosuch.key=1"), "unknown config section 'nosuch'"),
    _c("overrides", "NaN", lambda w: w.train("train.lr=nan"), "train.lr", "NaN"),
    _c("overrides", "out of range", lambda w: w.train("train.iterations=-3"), "train.iterations"),
    _c("overrides", "no '='", lambda w: w.train("iterations"), "unexpected argument 'iterations'"),
    # checkpoint files: safetensors + meta.json (eval --agent CKPT)
    _c("checkpoint", "truncated model.safetensors", lambda w: (truncate(w.best() / MODEL_FILE), w.eval(w.best()))[1], f"{MODEL_FILE}: truncated or damaged safetensors file"),
    _c("checkpoint", "flipped byte in model.safetensors", lambda w: (flip_last_byte(w.best() / MODEL_FILE), w.eval(w.best()))[1], MODEL_FILE, "sha256 differs"),
    _c("checkpoint", "weights of the wrong shape", lambda w: (resave_weights(w.best(), reshape_weight), w.eval(w.best()))[1], MODEL_FILE, "weights do not fit the model"),
    _c("checkpoint", "NaN weights", lambda w: (resave_weights(w.best(), nan_weight), w.eval(w.best()))[1], MODEL_FILE, "NaN"),
    _c("checkpoint", "model.safetensors a directory", lambda w: (to_dir(w.best() / MODEL_FILE), w.eval(w.best()))[1], MODEL_FILE, "a directory"),
    _c("checkpoint", "truncated meta.json", lambda w: (truncate(w.best() / META_FILE), w.eval(w.best()))[1], f"{META_FILE}: line "),
    _c("checkpoint", "meta.json a list", lambda w: (write_json(w.best() / META_FILE, [1]), w.eval(w.best()))[1], f"{META_FILE}: format: unsupported checkpoint format"),
    _c("checkpoint", "meta.json without policy", lambda w: (edit_json(w.best() / META_FILE, lambda m: m.pop("policy")), w.eval(w.best()))[1], f"{META_FILE}: policy: missing"),
    _c("checkpoint", "meta.json feat_dim a string", lambda w: (edit_json(w.best() / META_FILE, lambda m: m.update(feat_dim="wide")), w.eval(w.best()))[1], f"{META_FILE}: feat_dim"),
    _c("checkpoint", "brain state.json truncated", lambda w: (truncate(w.brain["state"] / "state.json"), w.brain_cache())[1], "brain_state/state.json: line "),
    _c("checkpoint", "brain state.json without lm", lambda w: (edit_json(w.brain["state"] / "state.json", lambda m: m.pop("lm")), w.brain_cache())[1], "brain_state/state.json: lm: missing"),
    _c("checkpoint", "brain best weights truncated", lambda w: (truncate(next(w.brain["state"].glob("ckpt/best_*")) / MODEL_FILE), w.brain_cache())[1], f"{MODEL_FILE}: truncated or damaged safetensors file"),
    # checkpoints.json: rebuilt from ckpt/ with a warning (eval --agent RUN, policy train --resume)
    _c("checkpoints.json", "truncated", lambda w: (truncate(w.run / "checkpoints.json"), w.eval(w.run))[1], "checkpoints.json", "rebuilt", warn=True, after=same_pointer),
    _c("checkpoints.json", "empty", lambda w: ((w.run / "checkpoints.json").write_text(""), w.eval(w.run))[1], "checkpoints.json", "rebuilt", warn=True, after=same_pointer),
    _c("checkpoints.json", "a list, not an object", lambda w: (write_json(w.run / "checkpoints.json", ["ckpt"]), w.eval(w.run))[1], "checkpoints.json", "rebuilt", warn=True, after=same_pointer),
    _c("checkpoints.json", "best a number", lambda w: (edit_json(w.run / "checkpoints.json", lambda p: p.update(best=5)), w.eval(w.run))[1], "checkpoints.json", "rebuilt", warn=True, after=same_pointer),
    _c("checkpoints.json", "not UTF-8", lambda w: (not_utf8(w.run / "checkpoints.json"), w.eval(w.run))[1], "checkpoints.json", "rebuilt", warn=True, after=same_pointer),
    _c("checkpoints.json", "a directory", lambda w: (to_dir(w.run / "checkpoints.json"), w.eval(w.run))[1], "checkpoints.json", "rebuilt", warn=True),
    _c("checkpoints.json", "truncated, policy train --resume", lambda w: (truncate(w.run / "checkpoints.json"), ["policy", "train", "--root", str(w.root), "--dataset", "R2R", "--config", "tiny", "--quiet", "--out", str(w.run), "--resume", *RUN_ARGS, "train.iterations=15"])[1], "checkpoints.json", "rebuilt", warn=True, after=resumed_to_15),
    # brain caches cache.h5: rebuilt (the writer) or bypassed (a reader) with a warning
    _c("brain cache", "not HDF5, brain cache", lambda w: (w.cache.write_text("junk"), w.brain_cache())[1], "cache.h5", "damaged", warn=True, after=cache_rebuilt),
    _c("brain cache", "truncated, brain cache", lambda w: (truncate(w.cache), w.brain_cache())[1], "cache.h5", "damaged", warn=True, after=cache_rebuilt),
    _c("brain cache", "part with short offsets, brain cache", lambda w: (cache_part(w, short_offsets), w.brain_cache())[1], "cache.h5", "damaged", warn=True, after=cache_rebuilt),
    _c("brain cache", "part without rows, brain cache", lambda w: (cache_part(w, drop_rows), w.brain_cache())[1], "cache.h5", "damaged", warn=True, after=cache_rebuilt),
    _c("brain cache", "not HDF5, policy train", lambda w: (w.cache.write_text("junk"), w.train(*w.atd()))[1], "cache.h5", "damaged", warn=True),
    _c("brain cache", "part with short offsets, policy train", lambda w: (cache_part(w, short_offsets), w.train(*w.atd()))[1], "cache.h5", "damaged", warn=True),
    _c("brain cache", "a directory, policy train", lambda w: (to_dir(w.cache), w.train(*w.atd()))[1], "cache.h5", "a directory", warn=True),
    _c("brain cache", "a directory, brain cache", lambda w: (to_dir(w.cache), w.brain_cache())[1], "cache.h5", "a directory"),
]  # fmt: skip


# ---- running a case ------------------------------------------------------------------------------------
def snapshot(ws: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under the workspace (lock files left out)."""
    out = {}
    for p in sorted(ws.rglob("*")):
        if p.is_file() and not p.name.endswith(LOCKS):
            out[p.relative_to(ws).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


# A tqdm progress bar (``Loading weights: 100%|...|``, transformers' LM loading, or a command's own bar) is not a
# message: its lines are left out before counting; every other line counts.
PROGRESS = re.compile(r"^[^:]*: *\d+%\|")


def messages(err: str) -> list[str]:
    """The lines of stderr that say something (progress bars left out; a bar's \\r redraws split off)."""
    return [x for x in re.split(r"[\r\n]", err) if x.strip() and not PROGRESS.match(x)]


def run_cli(case: Case, argv: list[str], capsys) -> tuple[int, str]:
    """(exit code, stderr) of the CLI on argv: in-process, or as a subprocess for ``case.proc``."""
    if case.proc:
        env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
        p = subprocess.run(
            [sys.executable, "-m", "textdreamer", *argv], capture_output=True, text=True, env=env, timeout=300
        )
        return p.returncode, p.stderr
    capsys.readouterr()
    with one_torch_thread():
        rc = main(argv)
    return rc, capsys.readouterr().err


def check_case(case: Case, world: Path, tmp: Path, capsys) -> str:
    """Run one case; assert what it must do; return its stderr line."""
    w = Workspace(world, tmp)
    argv = case.run(w)
    before = snapshot(tmp)
    rc, err = run_cli(case, argv, capsys)
    lines = messages(err)
    assert "Traceback" not in err, err
    if case.warn:
        said = [x for x in lines if x.startswith("textdreamer")]
        assert rc == 0, (rc, err)
        assert len(said) == 1 and said[0].startswith("textdreamer: warning: "), said
        line = said[0]
    else:
        assert rc == 2, (rc, err)
        assert len(lines) == 1 and lines[0].startswith("textdreamer: error: "), lines
        line = lines[0]
        after = snapshot(tmp)
        assert after == before, {
            "new": sorted(after.keys() - before.keys()),
            "removed": sorted(before.keys() - after.keys()),
            "changed": sorted(k for k in before.keys() & after.keys() if before[k] != after[k]),
        }
    for needle in case.needles:
        assert needle in line, (needle, line)
    if case.after is not None:
        case.after(w)
    return line


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case, world, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a relative default output would land in the workspace (and be seen)
    check_case(case, world, tmp_path, capsys)


def test_every_kind_has_three_corruptions():
    kinds: dict[str, int] = {}
    for c in CASES:
        kinds[c.kind] = kinds.get(c.kind, 0) + 1
    assert len(kinds) >= 12 and min(kinds.values()) >= 3, kinds
    assert len({c.id for c in CASES}) == len(CASES)
