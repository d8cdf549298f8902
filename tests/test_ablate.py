"""``textdreamer ablate``: rows x seeds trained and scored, mean ± Student-t CI, rerun skips, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from atdfixture import build_brains, one_torch_thread
from textdreamer.ablate import aggregate, format_table, mean_ci
from textdreamer.cli import main


@pytest.fixture(scope="module")
def brains(tmp_path_factory):
    """Tiny root, tiny LM and both brains (tests/atdfixture.py, as tests/test_atd.py)."""
    with one_torch_thread():
        root, _, dirs, _ = build_brains(tmp_path_factory.mktemp("ablate"))
        yield root, dirs


def _argv(brains, out, *extra):
    root, dirs = brains
    return [
        "ablate",
        "--root",
        str(root.path),
        "--dataset",
        "R2R",
        "--config",
        "tiny",
        "--out",
        str(out),
        "--quiet",
        *extra,
        f"policy.state_brain={dirs['state']}",
        f"policy.imagination_brain={dirs['imagination']}",
    ]


@pytest.mark.parametrize("values", [[1.0, 2.0], [3.0, 5.0, 4.5, 10.0], [0.0, 0.0, 0.0]])
def test_mean_ci_matches_scipy_t(values):
    mean, half = mean_ci(values)
    lo, hi = (
        stats.t.interval(0.95, len(values) - 1, loc=np.mean(values), scale=stats.sem(values))
        if np.std(values) > 0
        else (np.mean(values), np.mean(values))
    )
    assert mean == pytest.approx(np.mean(values))
    assert half == pytest.approx((hi - lo) / 2)
    assert mean_ci([7.5]) == (7.5, None)


def test_one_seed_table_shows_mean_and_n1():
    summary = {s: {m: 1.5 for m in ("TL", "NE", "OSR", "SR", "SPL")} for s in ("val_seen", "val_unseen")}
    md = format_table("t", "brains", {"none": aggregate({0: summary})}, 1)
    assert "| none | 1.50 (n=1) |" in md and "±" not in md


def test_structure_table_two_seeds_and_rerun_skips(brains, tmp_path, capsys):
    out = tmp_path / "abl"
    argv = _argv(
        brains,
        out,
        "--table",
        "structure",
        "--rows",
        "left_to_right,parallel",
        "--seeds",
        "2",
        "train.iterations=2",
        "train.threads=1",
    )
    assert main(argv) == 0
    printed = capsys.readouterr().out
    rep = json.loads((out / "structure" / "report.json").read_text())
    md = (out / "structure" / "report.md").read_text()
    assert md in printed and list(rep["rows"]) == ["left_to_right", "parallel"]
    assert "policy.text_encoder=lm" in rep["shared_overrides"]  # one encoder for every row
    for row, r in rep["rows"].items():
        line = next(x for x in md.splitlines() if x.startswith(f"| {row} |"))
        assert line.count("±") == 10  # 2 splits x 5 metrics
        assert set(r["seeds"]) == {"0", "1"}
        for s, run in r["seeds"].items():
            assert run["status"] == "trained"
            ckpt = json.loads((out / "structure" / row / f"seed{s}" / "checkpoints.json").read_text())
            assert ckpt["best"]
            meta = json.loads((out / "structure" / row / f"seed{s}" / "run.json").read_text())["config"]
            assert meta["train"]["seed"] == int(s) and meta["policy"]["sgca_variant"] == row
            assert meta["policy"]["text_encoder"] == "lm" and meta["policy"]["brains"] == "both"
        for split in ("val_seen", "val_unseen"):
            for m in ("TL", "NE", "OSR", "SR", "SPL"):
                cell = r["metrics"][split][m]
                vals = [r["seeds"][s][split][m] for s in ("0", "1")]
                assert cell["values"] == vals
                assert (cell["mean"], cell["ci95"]) == pytest.approx(mean_ci(vals))
                assert f"{cell['mean']:.2f} ± {cell['ci95']:.2f}" in line
    # paired differences against the first row, seed by seed
    ref, other = rep["rows"]["left_to_right"], rep["rows"]["parallel"]
    assert "paired_vs_left_to_right" not in ref
    for split in ("val_seen", "val_unseen"):
        for m in ("SR", "SPL"):
            diffs = [other["seeds"][s][split][m] - ref["seeds"][s][split][m] for s in ("0", "1")]
            cell = other["paired_vs_left_to_right"][split][m]
            assert cell["values"] == pytest.approx(diffs)
            assert (cell["mean"], cell["ci95"]) == pytest.approx(mean_ci(diffs))
    assert "## Paired differences vs left_to_right" in md
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("*.json")}
    assert main(argv) == 0  # rerun: nothing trained, nothing re-scored
    rep2 = json.loads((out / "structure" / "report.json").read_text())
    assert all(run["status"] == "skipped" for r in rep2["rows"].values() for run in r["seeds"].values())
    assert {k: v["metrics"] for k, v in rep2["rows"].items()} == {k: v["metrics"] for k, v in rep["rows"].items()}
    assert all(p.stat().st_mtime_ns == t for p, t in stamp.items() if "report" not in p.name)


def test_layers_and_structure_rows_in_both_sgca_forms(tmp_path):
    from textdreamer.ablate import plan_rows
    from textdreamer.policy.atd import CosineCrossAttentionLayer, PaperCrossAttentionLayer, make_injection

    dirs = [f"policy.{k}_brain={tmp_path}" for k in ("state", "imagination")]
    _, cfgs, _ = plan_rows("layers", None, 1, "tiny", tuple(dirs))
    assert list(cfgs) == ["1", "2", "3", "4", "1-residual_ln", "2-residual_ln", "3-residual_ln", "4-residual_ln"]
    for name, cfg in cfgs.items():
        want = (
            ("residual_ln", CosineCrossAttentionLayer)
            if name.endswith("residual_ln")
            else ("paper", PaperCrossAttentionLayer)
        )
        layers = make_injection(cfg.policy, 8).sgca.layers
        assert cfg.policy.sgca_form == want[0] and len(layers) == int(name[0])
        assert all(isinstance(layer, want[1]) for layer in layers)
    _, cfgs, _ = plan_rows("structure", None, 1, "tiny", tuple(dirs))
    assert list(cfgs) == [
        "left_to_right",
        "right_to_left",
        "parallel",
        "left_to_right-residual_ln",
        "right_to_left-residual_ln",
    ]
    assert [c.policy.sgca_variant for c in cfgs.values()] == [
        "left_to_right",
        "right_to_left",
        "parallel",
        "left_to_right",
        "right_to_left",
    ]
    assert cfgs["right_to_left-residual_ln"].policy.sgca_form == "residual_ln"


def test_blind_row_trains_blind_twins_of_the_brains(brains, tmp_path):
    _, dirs = brains
    out = tmp_path / "abl"
    argv = _argv(brains, out, "--table", "brains", "--rows", "blind", "--seeds", "1", "train.iterations=1")
    assert main([*argv, "train.threads=1"]) == 0
    row = json.loads((out / "brains" / "report.json").read_text())["rows"]["blind"]
    assert row["blind_brains"] == {"state": "trained", "imagination": "trained"} and row["policy_brains"] == "both"
    policy = json.loads((out / "brains" / "blind" / "seed0" / "run.json").read_text())["config"]["policy"]
    for kind in ("state", "imagination"):
        twin, sighted = (
            json.loads((d / "state.json").read_text()) for d in (out / "brains" / f"blind_{kind}", dirs[kind])
        )
        assert twin["config"] == {**sighted["config"], "zero_visual": True} and not sighted["config"]["zero_visual"]
        assert (twin["kind"], twin["lm_fingerprint"], twin["features"]) == (
            sighted["kind"],
            sighted["lm_fingerprint"],
            sighted["features"],
        )
        assert twin["best"]["digest"] != sighted["best"]["digest"]
        assert policy[f"{kind}_brain"] == str(out / "brains" / f"blind_{kind}")
        assert (out / "brains" / f"blind_{kind}" / "cache.h5").is_file()
    assert policy["brain_cache"] == ""  # each twin's own cache
    assert main([*argv, "train.threads=1"]) == 0  # rerun: twins and run skipped
    row = json.loads((out / "brains" / "report.json").read_text())["rows"]["blind"]
    assert row["blind_brains"] == {"state": "skipped", "imagination": "skipped"}
    assert row["seeds"]["0"]["status"] == "skipped"


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--table", "speed"], "unknown table"),
        (["--table", "layers", "--rows", "1,7"], "unknown row '7'"),
        (["--table", "structure", "--seeds", "0"], "at least 1 seed"),
        (["--table", "layers", "policy.sgca_layers=2"], "policy.sgca_layers"),
        (["--table", "structure", "policy.sgca_form=residual_ln"], "policy.sgca_form"),
        (["--table", "brains", "train.seed=3"], "train.seed"),
    ],
)
def test_bad_input_exits_2(tmp_path, capsys, extra, match):
    argv = ["ablate", "--root", str(tmp_path / "none"), "--out", str(tmp_path / "o"), "--config", "tiny", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "table,rows,match",
    [
        ("brains", "none,state", "policy.state_brain"),
        ("brains", "imagination", "policy.imagination_brain"),
        ("structure", None, "policy.state_brain"),
    ],
)
def test_brain_rows_need_brains(tmp_path, capsys, table, rows, match):
    argv = ["ablate", "--table", table, "--root", str(tmp_path), "--out", str(tmp_path / "o"), "--config", "tiny"]
    assert main(argv + (["--rows", rows] if rows else [])) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err


def test_interrupted_run_resumes(brains, tmp_path, monkeypatch, capsys):
    from textdreamer.train.policy_trainer import PolicyTrainer

    out = tmp_path / "abl"
    argv = _argv(
        brains,
        out,
        "--table",
        "layers",
        "--rows",
        "2",
        "--seeds",
        "1",
        "train.iterations=2",
        "train.ckpt_every=1",
        "train.threads=1",
    )
    step, calls = PolicyTrainer.train_step, []

    def killed_at_second(self, episodes):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return step(self, episodes)

    monkeypatch.setattr(PolicyTrainer, "train_step", killed_at_second)
    assert main(argv) == 130
    run = out / "layers" / "2" / "seed0"
    assert json.loads((run / "checkpoints.json").read_text())["last"] == "ckpt/iter_0000001"
    monkeypatch.setattr(PolicyTrainer, "train_step", step)
    assert main(argv) == 0
    rep = json.loads((out / "layers" / "report.json").read_text())
    assert rep["rows"]["2"]["seeds"]["0"]["status"] == "resumed"
    assert json.loads((run / "checkpoints.json").read_text())["last"] == "ckpt/iter_0000002"
    assert "| 2 | " in capsys.readouterr().out and "(n=1)" in (out / "layers" / "report.md").read_text()


def test_oracle_row_trains_and_evaluates_on_label_texts(brains, tmp_path):
    out = tmp_path / "abl"
    argv = _argv(brains, out, "--table", "brains", "--rows", "oracle", "--seeds", "1", "train.iterations=1")
    assert main([*argv, "train.threads=1"]) == 0
    row = json.loads((out / "brains" / "report.json").read_text())["rows"]["oracle"]
    assert row["policy_brains"] == "both" and row["seeds"]["0"]["status"] == "trained"
    assert {"val_seen", "val_unseen"} <= set(row["metrics"])
    policy = json.loads((out / "brains" / "oracle" / "seed0" / "run.json").read_text())["config"]["policy"]
    assert policy["brain_serve"] == "oracle"
