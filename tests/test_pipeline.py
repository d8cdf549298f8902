"""The main job end to end on the tiny preset: every stage, the report, the figures, and a rerun
that skips every finished stage."""
from __future__ import annotations

import json

import pytest

from textdreamer.cli import main

AGENTS = ("random", "greedy", "baseline", "ATD", "shortest")
STAGES = ("world", "featurize", "lm pretrain", "labels", "brains + cache", "policies", "evaluate", "figures")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "run"
    assert main(["run", "--preset", "tiny", "--out", str(out)]) == 0
    return out


def test_tiny_pipeline_report_and_figures(tiny_run):
    report = json.loads((tiny_run / "report.json").read_text())
    assert tuple(report["stages"]) == STAGES and not any(s["skipped"] for s in report["stages"].values())
    table = report["table"]
    assert tuple(table) == AGENTS
    for split in ("val_seen", "val_unseen"):
        assert table["shortest"][split]["SR"] == 100.0 and table["shortest"][split]["NE"] == 0.0
        for agent in AGENTS:
            assert {"TL", "NE", "OSR", "SR", "SPL"} <= set(table[agent][split])
    assert report["lm"]["heldout_loss"] > 0 and report["brains"]["state"]["step"] > 0
    md = (tiny_run / "report.md").read_text()
    assert all(f"| {a} |" in md for a in AGENTS) and "| brains + cache |" in md
    for name in ("curves_val_unseen.png", "sgca_attention.png", "episode_atd.png"):
        png = tiny_run / "figures" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert (tiny_run / "policy" / "atd" / "run.json").is_file()
    atd_cfg = json.loads((tiny_run / "policy" / "atd" / "run.json").read_text())["config"]["policy"]
    base_cfg = json.loads((tiny_run / "policy" / "baseline" / "run.json").read_text())["config"]["policy"]
    assert atd_cfg["brains"] == "both" and base_cfg["brains"] == "none"
    assert atd_cfg["text_encoder"] == base_cfg["text_encoder"]  # same instruction encoder in both rows


def test_rerun_skips_finished_stages(tiny_run, capsys):
    before = (tiny_run / "report.json").read_text()
    assert main(["run", "--preset", "tiny", "--out", str(tiny_run)]) == 0
    report = json.loads((tiny_run / "report.json").read_text())
    assert all(s["skipped"] for s in report["stages"].values())
    assert report["table"] == json.loads(before)["table"]
    assert "[policies] up to date, skipped" in capsys.readouterr().out
