"""Figures: SGCA attention maps (Fig. 3), SR/SPL curves (Fig. 4), episode plot with the brains' texts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from atdfixture import atd_and_baseline_runs, one_torch_thread
from textdreamer.cli import main
from textdreamer.errors import ConfigError, DataError
from textdreamer.viz.episode import run_episode, step_text_lines
from textdreamer.viz.figures import attention_maps, plot_attention, plot_curves, val_curves

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(root, ATD run with 2 SGCA layers, baseline run), each trained 2 iterations on tiny brains."""
    with one_torch_thread():
        yield atd_and_baseline_runs(tmp_path_factory.mktemp("figures"), "policy.sgca_layers=2")


def test_attention_maps_per_layer_rows_normalised_and_labelled(runs, tmp_path):
    root, atd, _ = runs
    maps = attention_maps(atd, root, "R2R", "val_unseen", "4_0", 1)
    assert len(maps.layers) == 2 and maps.row_kind == "state" and maps.col_kind == "imagination"
    nq, mk = maps.layers[0].shape
    assert all(a.shape == (nq, mk) for a in maps.layers)
    for a in maps.layers:
        assert np.allclose(a.sum(1), 1.0, atol=1e-5) and (a >= 0).all()
    assert len(maps.rows) == nq and len(maps.cols) == mk
    assert maps.rows[:4] == ["q0", "q1", "q2", "q3"] and maps.cols[0] == "q0"  # tiny brains: 4 queries
    assert maps.rows[-1] == maps.cols[-1] == "</s>"  # prompt tokens, as the LM encoder saw them
    assert maps.rows != maps.cols  # state and imagination prompts differ
    out = plot_attention(maps, tmp_path / "attn.png")
    assert out.read_bytes()[:8] == PNG
    assert (
        main(
            [
                "plot",
                "attention",
                "--run",
                str(atd),
                "--root",
                str(root.path),
                "--dataset",
                "R2R",
                "--instr-id",
                "4_0",
                "--step",
                "0",
                "--out",
                str(tmp_path / "cli.png"),
            ]
        )
        == 0
    )
    assert (tmp_path / "cli.png").read_bytes()[:8] == PNG


def test_attention_needs_sgca_and_a_reached_step(runs, tmp_path, capsys):
    root, atd, base = runs
    with pytest.raises(ConfigError, match="policy.brains=none"):
        attention_maps(base, root, "R2R", "val_unseen", "4_0", 0)
    with pytest.raises(ConfigError, match="--step 99"):
        attention_maps(atd, root, "R2R", "val_unseen", "4_0", 99)
    capsys.readouterr()
    rc = main(
        [
            "plot",
            "attention",
            "--run",
            str(base),
            "--root",
            str(root.path),
            "--dataset",
            "R2R",
            "--instr-id",
            "4_0",
            "--out",
            str(tmp_path / "x.png"),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no SGCA" in err[0] and not (tmp_path / "x.png").exists()


def _metrics(run, vals):
    run.mkdir(parents=True)
    recs = [{"event": "train", "iteration": 1, "total": 1.0}]
    for it, sr, spl in vals:
        recs.append({"event": "val", "iteration": it, "split": "val_unseen", "SR": sr, "SPL": spl, "NE": 5.0})
        recs.append({"event": "val", "iteration": it, "split": "val_seen", "SR": 99.0, "SPL": 99.0, "NE": 1.0})
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    return run


def test_curves_from_metrics(tmp_path, capsys):
    a = _metrics(tmp_path / "baseline", [(200, 10.0, 8.0), (400, 20.0, 15.0), (200, 12.0, 9.0)])  # 200 repeated
    b = _metrics(tmp_path / "atd", [(200, 15.0, 12.0), (400, 30.0, 25.0), (600, 35.0, 31.0)])
    assert val_curves(a, "val_unseen") == {"iteration": [200, 400], "SR": [12.0, 20.0], "SPL": [9.0, 15.0]}
    assert val_curves(b, "val_seen")["SR"] == [99.0, 99.0, 99.0]
    assert plot_curves([a, b], "val_unseen", tmp_path / "c.png", ["baseline", "ATD"]).read_bytes()[:8] == PNG
    with pytest.raises(DataError, match="val_test"):
        val_curves(a, "val_test")
    with pytest.raises(DataError, match="metrics.jsonl"):
        val_curves(tmp_path / "nothing", "val_unseen")
    with pytest.raises(ConfigError, match="--label"):
        plot_curves([a, b], "val_unseen", tmp_path / "d.png", ["only one"])
    capsys.readouterr()
    assert (
        main(
            [
                "plot",
                "curves",
                "--run",
                str(a),
                "--run",
                str(b),
                "--label",
                "baseline",
                "--label",
                "ATD",
                "--out",
                str(tmp_path / "cli.png"),
            ]
        )
        == 0
    )
    assert (tmp_path / "cli.png").read_bytes()[:8] == PNG


def test_episode_plot_of_an_atd_run_has_the_texts(runs, tmp_path):
    root, atd, base = runs
    trace = run_episode(root, atd, root.episodes("R2R", "val_unseen")[0])
    lines = step_text_lines(trace.steps, width=60)
    heads = [line for line, header in lines if header]
    assert len(heads) == len(trace.steps) and heads[-1].split("->")[1].split()[0] == "STOP"
    assert sum(line.startswith("  state:") for line, _ in lines) == len(trace.steps)
    assert sum(line.startswith("  imagination:") for line, _ in lines) == len(trace.steps)
    assert all(len(line) <= 62 for line, header in lines if not header)
    assert run_episode(root, base, root.episodes("R2R", "val_unseen")[0]).steps[0].state is None
    for run in (atd, base):
        out = tmp_path / f"{run.name}.png"
        assert (
            main(
                [
                    "plot",
                    "episode",
                    "--run",
                    str(run),
                    "--root",
                    str(root.path),
                    "--dataset",
                    "R2R",
                    "--instr-id",
                    "4_0",
                    "--out",
                    str(out),
                ]
            )
            == 0
        )
        assert out.read_bytes()[:8] == PNG
