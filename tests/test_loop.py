"""The one training loop: its LR schedule, best and last-two checkpoints, resume equal to an
uninterrupted run, fallback from a truncated last checkpoint (one-line warning), every one damaged."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors.torch import load_file

from textdreamer.checkpoint import load_into, read_pointer
from textdreamer.errors import DataError
from textdreamer.train.loop import TrainLoop, adamw, lr_schedule

STEPS = 12


def test_lr_schedule_is_both_former_ones():
    """Cosine to 0 (LM, brains: the former warmup_cosine) and constant / cosine to 0.1 (the policy)."""
    old_lm = lambda s, w, n: (s + 1) / w if s < w else 0.5 * (1 + math.cos(math.pi * min(s - w, n - w) / max(n - w, 1)))  # noqa: E731
    f = lr_schedule(5, 30)
    assert all(f(s) == pytest.approx(old_lm(s, 5, 30), rel=1e-15) for s in range(31))  # pi * k / n: last bit
    g = lr_schedule(4, 20, "cosine", floor=0.1)
    old_policy = lambda i: (i + 1) / 4 if i < 4 else 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, (i - 4) / 16)))  # noqa: E731
    assert all(g(i) == old_policy(i) for i in range(21))
    assert g(0) == 0.25 and g(4) == 1.0 and g(20) == pytest.approx(0.1) and g(12) == pytest.approx(0.55)
    assert lr_schedule(0, 20, "constant")(7) == 1.0
    with pytest.raises(Exception, match="train.schedule"):
        lr_schedule(0, 1, "linear")


def _run(out, stop_at: int | None = None, resume: bool = False):
    """A seeded toy regression through the loop: eval every 4 steps (best: the lowest loss), a
    checkpoint every 3; raises KeyboardInterrupt after the checkpoint of ``stop_at``."""
    torch.manual_seed(0)
    model = torch.nn.Linear(4, 1)
    x = torch.randn(64, 4)
    y = x @ torch.tensor([[1.0], [-2.0], [0.5], [3.0]])
    opt = adamw(model.parameters(), 0.05, 0.01)
    loop = TrainLoop(
        out,
        model.parameters(),
        opt,
        torch.optim.lr_scheduler.LambdaLR(opt, lr_schedule(2, STEPS)),
        STEPS,
        1.0,
        log_every=2,
        eval_every=4,
        ckpt_every=3,
        best_metric="val loss",
        best_mode="min",
        progress=False,
    )
    resumed = resume and loop.resume(lambda ck: load_into(model, ck)) is not None

    def step():
        idx = torch.randint(0, 64, (8,))  # the torch RNG: restored on resume
        return loop.optimize(lambda: {"loss": ((model(x[idx]) - y[idx]) ** 2).mean()})

    def evaluate():
        with torch.no_grad():
            return {"val": {"loss": float(((model(x) - y) ** 2).mean())}}

    def save(new_best):
        loop.save(model, {"toy": True}, {}, new_best)
        if loop.step == stop_at:
            raise KeyboardInterrupt

    loop.run(step, evaluate, save, resumed=resumed)
    return loop


def test_resume_equals_uninterrupted_and_falls_back_from_a_truncated_last(tmp_path, capsys):
    full = _run(tmp_path / "full")
    ptr = read_pointer(tmp_path / "full")
    assert (ptr["last"], ptr["previous"]) == ("ckpt/step_0000012", "ckpt/step_0000009")
    assert sorted(d.name for d in (tmp_path / "full/ckpt").iterdir()) == [
        f"best_{full.best['step']:07d}",
        "step_0000009",
        "step_0000012",
    ]
    assert ptr["best"] == f"ckpt/best_{full.best['step']:07d}" and ptr["best_score"] == full.best["score"]
    want = load_file(str(tmp_path / "full/ckpt/step_0000012/model.safetensors"))

    def same(run):
        got = load_file(str(run / "ckpt/step_0000012/model.safetensors"))
        assert all(torch.equal(got[k], want[k]) for k in want)

    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "cut", stop_at=9)
    log = tmp_path / "cut/metrics.jsonl"
    log.write_text(log.read_text() + '{"step": 10, "loss"')  # a line cut by the kill
    f = tmp_path / "cut/ckpt/step_0000009/model.safetensors"
    f.write_bytes(f.read_bytes()[:-10])  # the last checkpoint truncated: resume from step 8 (an evaluation)
    capsys.readouterr()
    res = _run(tmp_path / "cut", resume=True)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "step_0000009/model.safetensors: truncated or damaged safetensors file" in err[0]
    assert err[0].endswith("resuming from ckpt/step_0000008") and res.step == STEPS
    same(tmp_path / "cut")
    assert res.best == full.best
    steps = [json.loads(x)["step"] for x in log.read_text().splitlines()]
    assert steps == [json.loads(x)["step"] for x in (tmp_path / "full/metrics.jsonl").read_text().splitlines()]

    for d in ("step_0000009", "step_0000012"):
        (tmp_path / "cut/ckpt" / d / "state.json").write_text("{")
    with pytest.raises(DataError, match="no intact checkpoint to resume from") as e:
        _run(tmp_path / "cut", resume=True)
    assert len(str(e.value).splitlines()) == 1
