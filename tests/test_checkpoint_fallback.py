"""Damaged checkpoints: reading one is a one-line DataError naming the file; policy training keeps the
last two periodic checkpoints and ``--resume`` falls back to the previous one exactly as an
uninterrupted run; a damaged checkpoint given to ``eval --agent`` is a one-line error (exit 2)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from test_policy_train import add_features, one_line_error
from textdreamer.checkpoint import first_intact, load_checkpoint, load_weights, read_checkpoint, read_pointer
from textdreamer.cli import main
from textdreamer.config import load_config
from textdreamer.errors import DataError
from textdreamer.policy.atd import make_injection
from textdreamer.policy.model import GraphPolicy
from textdreamer.policy_config import PolicyConfig
from textdreamer.train.policy_trainer import PolicyTrainer
from tinyroot import make_tiny_root

ARGS = ["train.iterations=20", "train.ckpt_every=5", "train.val_every=10", "train.seed=3"]
BASELINE = Path(__file__).parent.parent / "models" / "r2r-cap-baseline"


def truncate(f: Path) -> None:
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def flip_last_byte(f: Path) -> None:
    b = bytearray(f.read_bytes())
    b[-1] ^= 0xFF
    f.write_bytes(bytes(b))


def iter_dirs(run: Path) -> list[str]:
    return sorted(d.name for d in (run / "ckpt").glob("iter_*"))


def train_cmd(root: Path, run: Path) -> list[str]:
    return ["policy", "train", "--root", str(root), "--dataset", "R2R", "--config", "tiny", *ARGS, "--out", str(run)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted 20-iteration run and the same run stopped right after its iteration-15 checkpoint."""
    base = tmp_path_factory.mktemp("fallback")
    root = make_tiny_root(base / "root")
    add_features(root)
    PolicyTrainer(load_config("tiny", ARGS), root, "R2R", base / "full", progress=False).run()
    orig = PolicyTrainer.save

    def stop_at_15(self, new_best=False):
        orig(self, new_best)
        if self.iteration == 15:
            raise KeyboardInterrupt

    PolicyTrainer.save = stop_at_15
    try:
        with pytest.raises(KeyboardInterrupt):
            PolicyTrainer(load_config("tiny", ARGS), root, "R2R", base / "cut", progress=False).run()
    finally:
        PolicyTrainer.save = orig
    return root, base / "full", base / "cut"


def test_only_the_last_two_periodic_checkpoints_and_the_best_are_kept(runs):
    _, full, cut = runs
    assert iter_dirs(full) == ["iter_0000015", "iter_0000020"]
    ptr = read_pointer(full)
    assert (ptr["last"], ptr["previous"]) == ("ckpt/iter_0000020", "ckpt/iter_0000015")
    assert (full / ptr["best"] / "model.safetensors").is_file()
    assert iter_dirs(cut) == ["iter_0000010", "iter_0000015"]
    assert read_pointer(cut)["previous"] == "ckpt/iter_0000010"


def test_truncated_last_checkpoint_resumes_from_the_previous_one_exactly(runs, tmp_path, capsys):
    root, full, cut = runs
    run = tmp_path / "run"
    shutil.copytree(cut, run)
    truncate(run / "ckpt" / "iter_0000015" / "model.safetensors")
    capsys.readouterr()
    assert main(train_cmd(root, run) + ["--resume", "--quiet"]) == 0
    warn = [x for x in capsys.readouterr().err.splitlines() if x.startswith("textdreamer")]
    assert len(warn) == 1 and warn[0].startswith("textdreamer: warning: "), warn
    assert "iter_0000015/model.safetensors: truncated or damaged safetensors file" in warn[0]
    assert warn[0].endswith("resuming from ckpt/iter_0000010")
    # weights, optimizer, RNG, sampler and best equal the uninterrupted run's
    a, b = full / "ckpt" / "iter_0000020", run / "ckpt" / "iter_0000020"
    for name in ("model.safetensors", "optimizer.safetensors"):
        x, y = load_file(str(a / name)), load_file(str(b / name))
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x), name
    sa, sb = (json.loads((d / "state.json").read_text()) for d in (a, b))
    assert sa == sb
    pa, pb = read_pointer(full), read_pointer(run)
    assert {k: pa[k] for k in ("best", "best_score", "best_iteration")} == {
        k: pb[k] for k in ("best", "best_score", "best_iteration")
    }
    assert iter_dirs(run) == ["iter_0000015", "iter_0000020"] and pb["previous"] == "ckpt/iter_0000015"

    def vals(d: Path) -> list[dict]:
        recs = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
        return [{k: v for k, v in r.items() if k != "val_s"} for r in recs if r["event"] == "val"]

    assert vals(run) == vals(full) and {r["iteration"] for r in vals(full)} == {10, 20}


def test_every_checkpoint_damaged_is_one_line_and_exit_2(runs, tmp_path, capsys):
    root, _, cut = runs
    run = tmp_path / "run"
    shutil.copytree(cut, run)
    flip_last_byte(run / "ckpt" / "iter_0000015" / "optimizer.safetensors")  # the header stays valid
    (run / "ckpt" / "iter_0000010" / "state.json").unlink()
    capsys.readouterr()
    assert main(train_cmd(root, run) + ["--resume", "--quiet"]) == 2
    msg = one_line_error(capsys)
    assert "no intact checkpoint to resume from" in msg
    assert "iter_0000015/optimizer.safetensors: damaged file (its sha256 differs" in msg
    assert "iter_0000010/state.json: not a resumable checkpoint" in msg
    assert iter_dirs(run) == ["iter_0000010", "iter_0000015"]  # nothing deleted


def test_damaged_checkpoint_given_to_eval_is_one_line(runs, tmp_path, capsys):
    root, full, _ = runs
    run = tmp_path / "run"
    shutil.copytree(full, run)
    ev = ["eval", "--root", str(root), "--dataset", "R2R", "--split", "val_seen", "--agent"]
    best = run / read_pointer(run)["best"]
    truncate(best / "model.safetensors")
    assert main(ev + [str(run)]) == 2  # the run's best: no silent fallback to another checkpoint
    assert f"{best.name}/model.safetensors: truncated or damaged safetensors file" in one_line_error(capsys)
    last = run / "ckpt" / "iter_0000020"
    (last / "model.safetensors").unlink()
    assert main(ev + [str(last)]) == 2
    assert "iter_0000020/model.safetensors: checkpoint file missing" in one_line_error(capsys)
    (run / "ckpt" / "iter_0000015" / "meta.json").write_text('{"format": 1, "pol')
    assert main(ev + [str(run / "ckpt" / "iter_0000015")]) == 2
    assert "iter_0000015/meta.json: line 1" in one_line_error(capsys)


def test_committed_baseline_and_the_old_pointer_still_load(tmp_path):
    """``models/r2r-cap-baseline`` (written before the digests and ``previous``) loads and resumes."""
    ptr = read_pointer(BASELINE)
    assert "previous" not in ptr
    meta = read_checkpoint(BASELINE / ptr["best"]).meta
    cfg = PolicyConfig(**meta["policy"])
    model = GraphPolicy(cfg, meta["feat_dim"], meta["text_dim"], injection=make_injection(cfg, None))
    load_weights(BASELINE / ptr["best"], model)
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embed" not in n]
    rest = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embed" not in n)]
    opt = torch.optim.AdamW([{"params": decay}, {"params": rest}])
    st = load_checkpoint(BASELINE / ptr["last"], model, opt)
    assert st["iteration"] == ptr["best_iteration"] and opt.state_dict()["state"]
    ck, damaged = first_intact(BASELINE, [ptr["last"], ptr.get("previous")])
    assert ck.path == BASELINE / ptr["last"] and damaged == []
    copy = tmp_path / "baseline"
    shutil.copytree(BASELINE, copy)
    truncate(copy / ptr["last"] / "state.json")
    last = Path(ptr["last"]).name
    with pytest.raises(DataError, match=rf"{last}/state.json: line 1 column \d+: malformed or truncated JSON"):
        first_intact(copy, [ptr["last"], ptr.get("previous")])


def test_shipped_models_hold_only_weights_and_metadata():
    """models/ carries safetensors weights and JSON/text metadata only: no caches, locks or pickles
    (caches are rebuilt with ``brain cache``), and at most 50 MB all told."""
    import subprocess

    repo = BASELINE.parent.parent
    files = subprocess.run(
        ["git", "ls-files", "models"], cwd=repo, capture_output=True, text=True, check=True
    ).stdout.split()
    if not files:  # not a git checkout (e.g. an sdist): check the folder itself
        files = [str(p.relative_to(repo)) for p in (repo / "models").rglob("*") if p.is_file()]
    allowed = (".safetensors", ".json", ".jsonl", ".md")
    assert files and [f for f in files if not f.endswith(allowed)] == []
    assert sum((repo / f).stat().st_size for f in files) <= 50 * 2**20
