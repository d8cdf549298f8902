"""Policy training: the loss sums BC and PID, a tiny run overfits, SIGKILL + --resume reproduces an
uninterrupted run, checkpoints load without pickles, eval of a run directory, bad inputs (exit 2)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from textdreamer.checkpoint import read_pointer
from textdreamer.cli import main
from textdreamer.commands.eval import summary_json
from textdreamer.config import load_config
from textdreamer.data.features import write_features
from textdreamer.data.root import DatasetRoot
from textdreamer.errors import ConfigError
from textdreamer.eval.scorer import score_file
from textdreamer.train.loop import KILL_ENV
from textdreamer.train.policy_trainer import PolicyTrainer
from tinyroot import EXCLUDED, SCANS, make_tiny_root

FEAT_DIM = 16


def add_features(root: Path, name: str = "rand", dim: int = FEAT_DIM, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    items = [
        (f"{s}_{vp}", rng.standard_normal((36, dim)).astype(np.float32))
        for s, vps in SCANS.items()
        for vp in vps
        if vp not in EXCLUDED
    ]
    return write_features(root / "features" / f"{name}.hdf5", items, {"name": name, "source": "random"})


@pytest.fixture
def feat_root(tiny_root) -> Path:
    add_features(tiny_root)
    return tiny_root


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A tiny run on the tiny root (shared by the eval / loading / bad-input tests)."""
    base = tmp_path_factory.mktemp("policy_run")
    root = make_tiny_root(base / "root")
    add_features(root)
    cfg = load_config("tiny", ["train.iterations=12", "train.ckpt_every=6"])
    PolicyTrainer(cfg, root, "R2R", base / "run", progress=False).run()
    return root, base / "run"


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path / "model.safetensors"))


# ---- the loss --------------------------------------------------------------------------------------
def test_loss_sums_bc_and_pid(feat_root, tmp_path):
    cfg = load_config("tiny", ["train.grad_clip=1000000000.0"])
    tr = PolicyTrainer(cfg, feat_root, "R2R", tmp_path / "run", progress=False)
    eps = tr.train_eps
    init = {k: v.clone() for k, v in tr.model.state_dict().items()}

    def step(bc_w, pid_w, seed=5):
        tr.model.load_state_dict(init)
        tr.tc.bc_weight, tr.tc.pid_weight = bc_w, pid_w
        torch.manual_seed(seed)
        stats = tr.train_step(eps)
        return stats, {n: p.grad.clone() for n, p in tr.model.named_parameters() if p.grad is not None}

    s_both, g_both = step(1.0, 1.0)
    s_bc, g_bc = step(1.0, 0.0)
    s_pid, g_pid = step(0.0, 1.0)
    s_lam, g_lam = step(0.2, 1.0)
    # the rollouts are the same whatever the weights: the terms agree across runs
    assert s_both["bc"] == pytest.approx(s_bc["bc"]) == pytest.approx(s_pid["bc"])
    assert s_both["pid"] == pytest.approx(s_bc["pid"]) == pytest.approx(s_pid["pid"])
    assert s_bc["bc"] > 0 and s_pid["pid"] > 0
    assert s_both["total"] == pytest.approx(s_both["bc"] + s_both["pid"])
    assert s_lam["total"] == pytest.approx(0.2 * s_lam["bc"] + s_lam["pid"])
    assert s_pid["total"] == pytest.approx(s_pid["pid"]) and s_bc["total"] == pytest.approx(s_bc["bc"])
    # gradients: lambda * grad(BC) + grad(PID); neither term is lost
    names = set(g_bc) | set(g_pid)
    zero = torch.zeros(())
    for n in names:
        gb, gp = g_bc.get(n, zero), g_pid.get(n, zero)
        assert torch.allclose(g_both.get(n, zero), gb + gp, atol=1e-6, rtol=1e-4), n
        assert torch.allclose(g_lam.get(n, zero), 0.2 * gb + gp, atol=1e-6, rtol=1e-4), n
    diff = sum(float((g_bc.get(n, zero) - g_pid.get(n, zero)).abs().sum()) for n in names)
    assert diff > 1e-3


def test_tiny_run_overfits_to_sr_100(feat_root, tmp_path):
    cfg = load_config(
        "tiny",
        [
            "train.iterations=60",
            "train.val_every=20",
            "train.ckpt_every=20",
            "train.val_splits=[train]",
            "train.best_split=train",
            "train.train_max_episodes=3",
            "train.val_max_episodes=3",
        ],
    )
    res = PolicyTrainer(cfg, feat_root, "R2R", tmp_path / "run", progress=False).run()
    assert res["last_val"]["train"]["SR"] == 100.0 and res["last_val"]["train"]["episodes"] == 3
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in recs if r["event"] == "train"]
    assert [r["iteration"] for r in recs if r["event"] == "val"] == [20, 40, 60]
    assert train[-1]["total"] < train[0]["total"]
    assert {"bc", "pid", "total", "lr", "grad_norm", "episodes_per_s"} <= set(train[0])
    assert list((tmp_path / "run" / "tb").glob("events.out.tfevents.*"))
    ptr = read_pointer(tmp_path / "run")
    assert ptr["best_metric"] == "train SPL" and (tmp_path / "run" / ptr["best"] / "model.safetensors").is_file()


# ---- checkpoints and resume ----------------------------------------------------------------------------
def test_sigkill_and_resume_matches_uninterrupted_run(feat_root, tmp_path):
    args = ["train.iterations=40", "train.ckpt_every=5", "train.val_every=20", "train.seed=3"]
    PolicyTrainer(load_config("tiny", args), feat_root, "R2R", tmp_path / "full", progress=False).run()

    run = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "textdreamer.cli",
        "policy",
        "train",
        "--root",
        str(feat_root),
        "--dataset",
        "R2R",
        "--config",
        "tiny",
        *args,
        "--out",
        str(run),
        "--quiet",
    ]
    # the run kills itself (SIGKILL) right after its 2nd checkpoint (iteration 10: ckpt_every=5), a known
    # point; stderr goes to a file (a pipe nobody reads could fill and stall the child)
    env = {**os.environ, KILL_ENV: "2@killed"}
    with open(tmp_path / "stderr.log", "wb") as err:
        proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env, timeout=300)
    stderr = (tmp_path / "stderr.log").read_text(errors="replace")[-2000:]
    assert proc.returncode == -signal.SIGKILL, stderr  # it died of the kill, not of an error of its own
    assert read_pointer(run)["last"] == "ckpt/iter_0000010", stderr
    res = PolicyTrainer(load_config("tiny", args), feat_root, "R2R", run, progress=False).run(resume=True)
    assert res["iteration"] == 40
    a, b = (
        weights(tmp_path / "full" / read_pointer(tmp_path / "full")["last"]),
        weights(run / read_pointer(run)["last"]),
    )
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert read_pointer(run)["best_score"] == read_pointer(tmp_path / "full")["best_score"]
    its = [
        json.loads(x)["iteration"]
        for x in (run / "metrics.jsonl").read_text().splitlines()
        if json.loads(x)["event"] == "train"
    ]
    assert its == sorted(set(its)) and its[-1] == 40  # records after the checkpoint were dropped, not doubled


def test_new_run_refuses_existing_dir_and_resume_checks_config(trained_run, tmp_path, capsys):
    root, run = trained_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    base = [
        "policy",
        "train",
        "--root",
        str(root),
        "--dataset",
        "R2R",
        "--config",
        "tiny",
        "--out",
        str(copy),
        "--quiet",
    ]
    assert main(base + ["train.iterations=12", "train.ckpt_every=6"]) == 2
    assert f"{copy}: run directory already holds a run: pass --resume or choose another --out" in one_line_error(capsys)
    assert main(base + ["--resume", "policy.hidden_size=64"]) == 2
    msg = one_line_error(capsys)
    assert f"{copy / 'run.json'}: the run was started with other settings (" in msg and "policy.hidden_size" in msg, msg


def test_loading_never_unpickles(trained_run, monkeypatch, tmp_path):
    from textdreamer.agents.policy import load_policy_agent

    def no_pickles(*a, **k):
        raise AssertionError("torch.load called")

    monkeypatch.setattr(torch, "load", no_pickles)
    root, run = trained_run
    agent = load_policy_agent(run, DatasetRoot(root))
    best = run / read_pointer(run)["best"]
    w = weights(best)
    assert all(torch.equal(w[k], v) for k, v in agent.model.state_dict().items())
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    cfg = load_config("tiny", ["train.iterations=14", "train.ckpt_every=6"])
    assert PolicyTrainer(cfg, root, "R2R", copy, progress=False).run(resume=True)["iteration"] == 14


def test_baseline_run_before_sgca_form_resumes_with_todays_defaults(trained_run, tmp_path):
    """SGCA keys do not block the resume of a run without SGCA (brains=none) stored with older defaults."""
    root, run = trained_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    rec = json.loads((copy / "run.json").read_text())
    rec["config"]["policy"].pop("sgca_form")
    rec["config"]["policy"]["sgca_layers"] = 1
    (copy / "run.json").write_text(json.dumps(rec))
    cfg = load_config("tiny", ["train.iterations=14", "train.ckpt_every=6"])
    assert PolicyTrainer(cfg, root, "R2R", copy, progress=False).run(resume=True)["iteration"] == 14
    with pytest.raises(ConfigError, match="policy.hidden_size"):
        PolicyTrainer(load_config("tiny", ["policy.hidden_size=64"]), root, "R2R", copy, progress=False).run(
            resume=True
        )


# ---- eval of a run directory ---------------------------------------------------------------------------
def test_eval_run_dir_writes_leaderboard_and_submission(trained_run, tmp_path, capsys):
    from textdreamer.eval.leaderboard import read_leaderboard

    root, run = trained_run
    out = tmp_path / "lb.json"
    assert (
        main(
            [
                "eval",
                "--root",
                str(root),
                "--dataset",
                "R2R",
                "--split",
                "val_unseen",
                "--agent",
                str(run),
                "--out",
                str(out),
                "--json",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 3
    # the printed summary is the score of the trajectories written; success implies oracle success
    assert summary == summary_json(score_file(DatasetRoot(root), "R2R", "val_unseen", out)[0])
    assert summary["SR"] <= summary["OSR"]
    trajs = read_leaderboard(out)
    g = DatasetRoot(root).graph("scanA")
    for t in trajs.values():  # every hop is an edge (multi-hop moves expanded)
        vps = [s[0] for s in t]
        assert all(a == b or g.is_edge(a, b) for a, b in zip(vps, vps[1:]) if a in g)
    ckpt = run / read_pointer(run)["last"]
    sub = tmp_path / "test.json"
    assert (
        main(
            [
                "eval",
                "--root",
                str(root),
                "--dataset",
                "R2R",
                "--split",
                "test",
                "--agent",
                str(ckpt),
                "--out",
                str(sub),
                "--json",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == {"submission": str(sub), "episodes": 1}
    assert list(read_leaderboard(sub)) == ["6_0"]


# ---- bad inputs: one line, exit 2 ------------------------------------------------------------------------
def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    err = [x for x in err if x.startswith("textdreamer")]
    assert len(err) == 1 and err[0].startswith("textdreamer: error: "), err
    return err[0]


def test_bad_inputs_exit_2(trained_run, tiny_root, tmp_path, capsys):
    root, run = trained_run
    train = ["policy", "train", "--root", str(tiny_root), "--dataset", "R2R", "--config", "tiny", "--quiet"]
    assert main(train + ["--out", str(tmp_path / "a")]) == 2  # the root has no feature file
    assert "feature file" in one_line_error(capsys)
    add_features(tiny_root)
    assert main(train + ["--features", "nope", "--out", str(tmp_path / "b")]) == 2
    assert "nope.hdf5: feature file not found" in one_line_error(capsys)
    assert main(train + ["train.no_such_key=1", "--out", str(tmp_path / "c")]) == 2
    assert "no_such_key" in one_line_error(capsys)
    assert main(train + ["--config", "nopreset", "--out", str(tmp_path / "d")]) == 2
    assert "nopreset" in one_line_error(capsys)
    # evaluation on features of another width than the checkpoint's
    other = make_tiny_root(tmp_path / "other")
    add_features(other, name="rand", dim=FEAT_DIM + 4)
    ev = ["eval", "--root", str(other), "--dataset", "R2R", "--split", "val_seen", "--agent", str(run)]
    assert main(ev) == 2
    msg = one_line_error(capsys)
    assert "dimension 20" in msg and "dimension 16" in msg
    # evaluation where the checkpoint's feature file is missing
    bare = make_tiny_root(tmp_path / "bare")
    assert main(["eval", "--root", str(bare), "--dataset", "R2R", "--split", "val_seen", "--agent", str(run)]) == 2
    assert "rand.hdf5: feature file not found" in one_line_error(capsys)


@pytest.mark.parametrize(
    "override, key",
    [
        ("policy.brain_tokens=-1", "policy.brain_tokens"),
        ("policy.sgca_layers=5", "policy.sgca_layers"),
        ("policy.brains=all", "policy.brains"),
        ("policy.sgca_variant=up", "policy.sgca_variant"),
        ("policy.num_heads=3", "policy.num_heads"),
        ("run.zero_shot=[R2R]", "run.zero_shot"),
        ("run.jobs=0", "run.jobs"),
        ("policy.state_brain=/nowhere", "policy.state_brain"),
        ("state_brain=/nowhere", "policy.state_brain"),
        ("train.best_split=test", "train.best_split"),
        ("train.bc_warmup_iters=-1", "train.bc_warmup_iters"),
        ("run.policy_val_points=-2", "run.policy_val_points"),
        ("train.lr=-1", "train.lr"),  # (an impossible train value stopped run only at its policies stage)
        ("train.grad_clip=-1", "train.grad_clip"),
        ("train.iterations=abc", "override train.iterations"),
    ],
)
def test_impossible_values_are_rejected_before_any_stage_runs(override, key, tmp_path, capsys):
    """A bad value stops ``run`` (and every other command) with one line naming the key, writing nothing."""
    out = tmp_path / "run"
    assert main(["run", "--config", "tiny", "--out", str(out), override]) == 2
    msg = one_line_error(capsys)
    assert f"config key {key}:" in msg or f"textdreamer run sets {key} itself" in msg
    assert not out.exists()


@pytest.mark.parametrize(
    "override, key",
    [
        # wrong types
        ("train.iterations=abc", "train.iterations"),
        ("train.lr=[1]", "train.lr"),
        ("train.batch_size=2.5", "train.batch_size"),
        ("train.seed=true", "train.seed"),
        ("train.grad_clip=abc", "train.grad_clip"),
        ("train.val_splits=val_seen", "train.val_splits"),
        # impossible values
        ("train.iterations=0", "train.iterations"),
        ("train.log_every=0", "train.log_every"),
        ("train.lr=-1", "train.lr"),
        ("train.lr=0", "train.lr"),
        ("train.grad_clip=-1", "train.grad_clip"),
        ("train.weight_decay=-0.1", "train.weight_decay"),
        ("train.warmup_iters=-1", "train.warmup_iters"),
        ("train.val_every=-1", "train.val_every"),
        ("train.val_max_episodes=-1", "train.val_max_episodes"),
        ("train.threads=-1", "train.threads"),
        ("train.schedule=linear", "train.schedule"),
        ("train.device=tpu", "train.device"),
        ("train.val_splits=[]", "train.val_splits"),
        ("train.bc_weight=-1", "train.bc_weight"),
    ],
)
def test_policy_train_rejects_bad_train_values_in_one_line(override, key, feat_root, tmp_path, capsys):
    """``policy train`` on a root it could train on: a wrong type or an impossible value of the train
    section is exit 2 with one stderr line naming the key, before the run directory is created."""
    out = tmp_path / "run"
    argv = ["policy", "train", "--root", str(feat_root), "--dataset", "R2R", "--config", "tiny", "--quiet"]
    assert main([*argv, "--out", str(out), override]) == 2
    captured = capsys.readouterr()
    lines = [x for x in captured.err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("textdreamer: error: config key"), captured.err
    assert f"{key}:" in lines[0] or f"{key} /" in lines[0], lines[0]
    assert not out.exists() and captured.out == ""


def test_train_devices_match_the_trainer():
    from textdreamer.policy_config import TRAIN_DEVICES
    from textdreamer.train.distributed import DEVICES

    assert TRAIN_DEVICES == DEVICES


def test_run_with_a_missing_root_is_one_line(tmp_path, capsys):
    assert main(["run", "--root", str(tmp_path / "nope"), "--dataset", "R2R", "--out", str(tmp_path / "o")]) == 2
    assert "nope: dataset root not found" in one_line_error(capsys)


def test_bc_warmup_runs_the_teacher_rollout_alone(feat_root, tmp_path):
    cfg = load_config(
        "tiny",
        [
            "train.iterations=4",
            "train.bc_warmup_iters=2",
            "train.val_splits=[train]",
            "train.best_split=train",
            "train.val_max_episodes=2",
            "train.log_every=1",
        ],
    )
    PolicyTrainer(cfg, feat_root, "R2R", tmp_path / "run", progress=False).run()
    recs = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in recs if r["event"] == "train"]
    assert [r["pid"] for r in train[:2]] == [0.0, 0.0] and all(r["pid"] > 0 for r in train[2:])
    assert all(r["total"] == r["bc"] for r in train[:2])
    assert all(r["total"] != r["bc"] for r in train[2:])
