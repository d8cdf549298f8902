"""Multi-process policy training (torchrun, gloo on CPU): sharded validation gathered on rank 0
equals a single-process evaluation; a 2-process training run writes its files once (rank 0), its
ranks end with identical weights and its gradient equals a single-process one on the whole batch;
a 2-process run resumed with ``torchrun -m textdreamer.cli policy train --resume`` ends with the
weights of an uninterrupted one."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from dist_worker import validation_trainer
from test_policy_train import add_features
from textdreamer.checkpoint import read_pointer
from textdreamer.config import load_config
from textdreamer.train import distributed
from textdreamer.train.policy_trainer import PolicyTrainer
from tinyroot import make_tiny_root

WORKER = Path(__file__).with_name("dist_worker.py")
VAL = ["train.val_splits=[train,val_seen,val_unseen]"]


def torchrun(*args: str, n: int = 2, timeout: float = 180) -> None:
    """``torchrun --standalone --nproc_per_node=n args`` (a script or ``-m module`` and its arguments;
    standalone: a rendezvous on a free local port): n CPU processes (gloo), one thread each.

    At the deadline, or when the test is interrupted, torchrun gets SIGTERM (it stops its ranks, each in
    a session of its own), then SIGKILL; any rank still alive (found by a token in its environment) is
    killed too, so that none outlives the test. Output goes to files (a rank holding a pipe could block
    the read); the failure message holds the end of stderr."""
    token = f"{os.getpid()}-{time.monotonic_ns()}"
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env |= {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TEXTDREAMER_TEST_TORCHRUN": token}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={n}", *args]
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        timed_out = False
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
        finally:
            if proc.poll() is None:  # the deadline passed or the test was interrupted
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
            _kill_by_token(token)
        err.seek(0)
        stderr = err.read().decode(errors="replace")[-3000:]
    what = f"torchrun {' '.join(args)}"
    assert not timed_out, f"{what} did not finish in {timeout} s; stderr:\n{stderr}"
    assert proc.returncode == 0, f"{what} exited {proc.returncode}; stderr:\n{stderr}"


def _kill_by_token(token: str) -> None:
    """SIGKILL this user's processes whose environment holds TEXTDREAMER_TEST_TORCHRUN=token (Linux /proc)."""
    needle = f"TEXTDREAMER_TEST_TORCHRUN={token}".encode()
    for environ in Path("/proc").glob("[0-9]*/environ"):
        try:
            if needle in environ.read_bytes().split(b"\0"):
                os.kill(int(environ.parent.name), signal.SIGKILL)
        except (OSError, ValueError):  # gone, or another user's
            continue


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    r = make_tiny_root(tmp_path_factory.mktemp("dist") / "root")
    add_features(r)
    return r


def test_single_process_helpers_are_identity():
    assert not distributed.active() and distributed.world_size() == 1 and distributed.is_main()
    assert distributed.shard([3, 1, 2]) == [3, 1, 2]
    assert distributed.gather_objects({"a": 1}) == [{"a": 1}] == distributed.all_gather_objects({"a": 1})
    assert distributed.broadcast_object(5) == 5 and distributed.sum_floats({"x": 1.5}) == {"x": 1.5}
    assert distributed.resolve_device("cpu") == torch.device("cpu")


def test_sharded_validation_equals_single_process(root, tmp_path):
    PolicyTrainer(
        load_config("tiny", ["train.iterations=6", "train.ckpt_every=6"]), root, "R2R", tmp_path / "run", progress=False
    ).run()
    ckpt = tmp_path / "run" / read_pointer(tmp_path / "run")["last"]
    single = validation_trainer(root, ckpt, VAL, tmp_path / "scratch").validate()
    torchrun(str(WORKER), "validate", str(root), str(ckpt), str(tmp_path), *VAL)
    got = json.loads((tmp_path / "val.json").read_text())
    assert got["world"] == 2
    assert set(single) == {"train", "val_seen", "val_unseen"} and single["train"]["episodes"] == 3
    assert got["val"] == single  # every metric of every split, exactly


def test_two_process_training_matches_one_process_step(root, tmp_path):
    # BC only: the update does not depend on the (per-rank) sampling RNG, so the 2-process gradient
    # on shards of 2 + 1 episodes must equal the 1-process gradient on the 3 episodes (no clipping,
    # which would hide a wrong scale)
    args = [
        "train.iterations=2",
        "train.ckpt_every=1",
        "train.log_every=1",
        "train.val_every=0",
        "train.bc_weight=1.0",
        "train.pid_weight=0.0",
        "train.seed=4",
        "train.grad_clip=1000000000.0",
    ]
    run = tmp_path / "run"
    torchrun(str(WORKER), "train", str(root), str(run), str(tmp_path), *args)
    res = json.loads((tmp_path / "train.json").read_text())
    assert res["world"] == 2 and res["iteration"] == 2
    w0, w1 = load_file(str(tmp_path / "rank0.safetensors")), load_file(str(tmp_path / "rank1.safetensors"))
    assert w0.keys() == w1.keys() and all(torch.equal(w0[k], w1[k]) for k in w0)  # ranks in sync
    ckpt = load_file(str(run / read_pointer(run)["last"] / "model.safetensors"))
    assert ckpt.keys() == {k for k in w0 if not k.startswith("grad.")} and all(
        torch.equal(ckpt[k], w0[k]) for k in ckpt
    )
    # files written once, by rank 0
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in recs if r["event"] == "train"] == [1, 2]
    assert sorted(r["split"] for r in recs if r["event"] == "val") == ["val_seen", "val_unseen"]
    assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 1
    assert sorted(p.name for p in (run / "ckpt").iterdir()) == ["best_0000002", "iter_0000001", "iter_0000002"]
    state = json.loads((run / read_pointer(run)["last"] / "state.json").read_text())
    assert len(state["trainer"]["rank_rng"]) == 1  # rank 1's RNG state, for an exact resume
    # the same update in one process
    one = PolicyTrainer(load_config("tiny", args), root, "R2R", tmp_path / "one", progress=False)
    one.run()
    grads = {n: p.grad for n, p in one.model.named_parameters() if p.grad is not None}
    assert {f"grad.{n}" for n in grads} == {k for k in w0 if k.startswith("grad.")}
    # the summed shard gradients of the last step are the whole batch's. (Weights are not compared:
    # AdamW divides by sqrt(v), which blows float noise in near-0 gradients up to ~lr-sized steps, e.g.
    # the action head's output bias, whose exact gradient is 0 as softmax is shift invariant.)
    for n, g in grads.items():
        assert torch.allclose(w0[f"grad.{n}"], g, rtol=1e-4, atol=1e-6), n
    one_recs = [json.loads(x) for x in (tmp_path / "one" / "metrics.jsonl").read_text().splitlines()]
    for a, b in zip([r for r in recs if r["event"] == "train"], [r for r in one_recs if r["event"] == "train"]):
        assert a["bc"] == pytest.approx(b["bc"], rel=1e-5) and a["total"] == pytest.approx(b["total"], rel=1e-5)


def test_two_process_cli_resume_matches_uninterrupted_run(root, tmp_path):
    # PID on: rank 1 samples from its own RNG stream, saved in the checkpoint and restored on resume
    cli = [
        "-m",
        "textdreamer.cli",
        "policy",
        "train",
        "--root",
        str(root),
        "--dataset",
        "R2R",
        "--config",
        "tiny",
        "--quiet",
        "train.ckpt_every=1",
        "train.val_every=0",
        "train.seed=7",
    ]
    torchrun(*cli, "train.iterations=3", "--out", str(tmp_path / "full"))
    torchrun(*cli, "train.iterations=2", "--out", str(tmp_path / "cut"))
    torchrun(*cli, "train.iterations=3", "--out", str(tmp_path / "cut"), "--resume")
    a = load_file(str(tmp_path / "full" / "ckpt" / "iter_0000003" / "model.safetensors"))
    b = load_file(str(tmp_path / "cut" / "ckpt" / "iter_0000003" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
