"""SIGKILL at a known point, then resume: a brain's training and a ``textdreamer run`` stage.

The kill is the training loop's own (``$TEXTDREAMER_KILL_AFTER_CHECKPOINT``, train/loop.py): the process
SIGKILLs itself right after its Nth checkpoint is complete, so the tests know where it died and no
time window is involved (policy training: tests/test_policy_train.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file

from atdfixture import one_torch_thread
from textdreamer.brains.labels import collect_labels
from textdreamer.checkpoint import read_pointer
from textdreamer.cli import main
from textdreamer.config import load_config
from textdreamer.data.root import DatasetRoot
from textdreamer.train.lm_trainer import pretrain_lm
from textdreamer.train.loop import KILL_ENV
from tinyroot import make_tiny_root, write_random_features

BRAIN_ARGS = ("--brain", "state", "--dataset", "R2R", "--config", "tiny", "brain.steps=20")


@pytest.fixture(scope="module")
def brain_setup(tmp_path_factory):
    """A tiny root with random view features, both brains' labels and a tiny LM."""
    base = tmp_path_factory.mktemp("kill")
    root = DatasetRoot(make_tiny_root(base / "root"))
    write_random_features(root, 16)
    for kind in ("state", "imagination"):  # (the LM corpus holds both kinds' train labels)
        collect_labels(root, "R2R", kind, ["train", "val_seen", "val_unseen"])
    with one_torch_thread():
        pretrain_lm(root, "R2R", load_config("tiny", ["lm.steps=20"]).lm, base / "lm", log=lambda *_: None)
    return root, base / "lm"


def _brain_train(root, lm, out, *extra, kill: str | None = None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != KILL_ENV} | {"OMP_NUM_THREADS": "1"}
    if kill:
        env[KILL_ENV] = kill
    cmd = [sys.executable, "-m", "textdreamer.cli", "brain", "train", "--root", str(root.path), "--lm", str(lm)]
    return subprocess.run(
        [*cmd, *BRAIN_ARGS, "--out", str(out), *extra], env=env, capture_output=True, text=True, timeout=300
    )


def test_a_brain_killed_after_a_checkpoint_resumes_to_the_uninterrupted_weights(brain_setup, tmp_path):
    root, lm = brain_setup
    full = _brain_train(root, lm, tmp_path / "full")
    assert full.returncode == 0, full.stderr[-2000:]
    cut = tmp_path / "cut"
    killed = _brain_train(root, lm, cut, kill="1@cut")  # eval_every 10: its 1st checkpoint is step 10's
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert read_pointer(cut)["last"] == "ckpt/step_0000010"
    assert json.loads((cut / "state.json").read_text())["step"] == 10
    resumed = _brain_train(root, lm, cut, "--resume", kill="1@other")  # another run's kill: not this one
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    a, b = (load_file(str(d / read_pointer(d)["last"] / "model.safetensors")) for d in (tmp_path / "full", cut))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    full_steps, steps = (
        [json.loads(x)["step"] for x in (d / "metrics.jsonl").read_text().splitlines()]
        for d in (tmp_path / "full", cut)
    )
    assert steps == full_steps and steps[-1] == 20  # the log kept to the checkpoint, then continued: not doubled


def test_a_bad_kill_setting_is_refused_with_its_name(brain_setup, tmp_path):
    root, lm = brain_setup
    res = _brain_train(root, lm, tmp_path / "b", kill="soon")
    assert res.returncode == 2
    assert f"${KILL_ENV}='soon': expected N or N@RUN_DIR_NAME with N >= 1" in res.stderr.strip().splitlines()[-1]


def test_a_run_stage_killed_after_a_checkpoint_resumes_it(tmp_path, monkeypatch, capsys):
    """``textdreamer run``: the LM (a side-by-side job of its stage) kills itself after its first
    checkpoint; the run stops naming the job and its exit; run again, the stages before are up to date
    and the LM resumes from that checkpoint (its directory kept, its log continued) to the end."""
    out = tmp_path / "run"
    args = ["run", "--config", "tiny", "--out", str(out), "run.figures=false"]
    monkeypatch.setenv(KILL_ENV, "1@lm")  # the spawned jobs inherit it; only the run in ``lm`` dies
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"stage job lm failed (exit {-signal.SIGKILL}; log {out / 'logs' / 'lm.log'})" in err, err
    marker_dir = out / ".stages"
    assert {p.stem for p in marker_dir.glob("*.json")} == {"world", "featurize", "labels"}
    log = (out / "logs" / "lm.log").read_text()
    assert read_pointer(out / "lm")["last"] == "ckpt/step_0000015", log[-2000:]  # lm.eval_every 15
    first = [json.loads(x)["step"] for x in (out / "lm" / "pretrain_log.jsonl").read_text().splitlines()]
    assert first == list(range(1, 16))
    monkeypatch.delenv(KILL_ENV)
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert [n for n, s in report["stages"].items() if s["skipped"]] == ["world", "featurize", "labels"]
    assert not list(out.glob("lm.old-*"))  # resumed in place, not moved aside and retrained
    steps = [json.loads(x)["step"] for x in (out / "lm" / "pretrain_log.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 31))  # kept to the checkpoint, then continued
    assert "lm pretrain: resuming at step 15" in (out / "logs" / "lm.log").read_text()
