"""The main job end to end on the tiny preset: every stage, the report, the figures, and a rerun
that skips every finished stage."""

from __future__ import annotations

import json
import re
from types import SimpleNamespace

import pytest

from textdreamer.cli import main

AGENTS = ("random", "greedy", "baseline", "ATD", "shortest")
STAGES = (
    "world",
    "featurize",
    "labels",
    "lm pretrain + baseline",
    "brains + cache",
    "fine-tune",
    "evaluate",
    "figures",
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "run"
    assert main(["run", "--config", "tiny", "--out", str(out)]) == 0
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
    # the brains' validation split, where their best checkpoint was chosen (never val_unseen)
    assert report["brains"]["state"]["val_split"] == "val_seen" and re.search(
        r"- state brain \(LM: t5 [^)]+\): val_seen loss ", md
    )
    for name in ("curves_val_unseen.png", "sgca_attention.png", "episode_atd.png"):
        png = tiny_run / "figures" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    runs = {
        k: json.loads((tiny_run / "policy" / k / "run.json").read_text())["config"] for k in ("atd_ft", "baseline_ft")
    }
    atd_cfg, base_cfg = runs["atd_ft"]["policy"], runs["baseline_ft"]["policy"]
    assert atd_cfg["brains"] == "both" and base_cfg["brains"] == "none"
    assert atd_cfg["text_encoder"] == base_cfg["text_encoder"]  # same instruction encoder in both rows
    # run.fine_tune: both rows fine-tune the baseline trained beside the LM, for the same iterations
    pre = str(tiny_run / "policy" / "baseline")
    assert {c["train"]["init_from"] for c in runs.values()} == {pre}
    assert {c["train"]["iterations"] for c in runs.values()} == {4}
    assert report["training"]["ATD"] == {"iterations": 4, "init_from": pre, "init_iteration": 20}
    assert f"- ATD: 4 iterations fine-tuned from {pre} (iteration 20)" in md


def test_trained_rows_are_scored_on_their_own_validation_and_read_the_instructions_encoded_ahead(tiny_run):
    """The evaluate stage scores baseline and ATD on the greedy trajectories their best checkpoint's
    validation stored (best_N/predictions, the whole splits), which equal decoding that checkpoint
    again; the featurize stage encoded every instruction the policy runs read."""
    from textdreamer.agents.base import run_agent
    from textdreamer.agents.policy import resolve_checkpoint
    from textdreamer.agents.registry import make_agent
    from textdreamer.data.annotations import text_key
    from textdreamer.data.root import DatasetRoot
    from textdreamer.eval.leaderboard import read_leaderboard
    from textdreamer.policy.instruction import InstructionStore, MiniLMInstructionEncoder
    from textdreamer.train.policy_trainer import PREDICTIONS, instruction_items, run_episodes

    root = DatasetRoot(tiny_run / "world")

    def steps(trajs):
        return {i: [(vp, round(h, 5), round(e, 5)) for vp, h, e in t] for i, t in trajs.items()}

    for label, run_dir in (("baseline", "baseline_ft"), ("ATD", "atd_ft")):
        run_dir = tiny_run / "policy" / run_dir
        for split in ("val_seen", "val_unseen"):
            episodes = root.episodes("SYN", split)
            stored = read_leaderboard(resolve_checkpoint(run_dir) / PREDICTIONS / f"{split}.json")
            assert list(stored) == [ep.instr_id for ep in episodes]
            assert read_leaderboard(tiny_run / "eval" / f"{label}_{split}.json") == stored
            fresh = run_agent(make_agent(str(run_dir), root), root, episodes, progress=False)
            assert steps(fresh) == steps(stored), (label, split)
    cfg = json.loads((tiny_run / "policy" / "baseline" / "run.json").read_text())["config"]
    ids = {text_key(*item) for item in instruction_items(*run_episodes(root, "SYN", SimpleNamespace(**cfg["train"])))}
    store = InstructionStore.for_root(root.work, MiniLMInstructionEncoder(max_len=cfg["policy"]["text_max_len"]))
    assert ids and set(store.read(ids)) == ids


def test_rerun_skips_finished_stages(tiny_run, capsys):
    before = (tiny_run / "report.json").read_text()
    assert main(["run", "--config", "tiny", "--out", str(tiny_run)]) == 0
    report = json.loads((tiny_run / "report.json").read_text())
    assert all(s["skipped"] for s in report["stages"].values())
    assert report["table"] == json.loads(before)["table"]
    assert "[fine-tune] up to date, skipped" in capsys.readouterr().out


def test_rerun_after_a_new_config_key_at_its_off_default_skips(tiny_run, capsys):
    """Markers written before a config key existed still count when the key is at its off default;
    a key set away from it (or any changed value) reruns the stage."""
    from textdreamer.config import compatible
    from textdreamer.pipeline import Stage

    marker = tiny_run / ".stages" / "brains + cache.json"
    done = json.loads(marker.read_text())
    assert done["inputs"]["brain"]["visual_gate"] is False
    old = json.loads(json.dumps(done))
    del old["inputs"]["brain"]["visual_gate"]  # as written by a version without brain.visual_gate
    old["digest"] = Stage("brains + cache", old["inputs"], [], lambda: None).digest()
    marker.write_text(json.dumps(old))
    # the later markers were written by that version too: their "after" lists hold its digests
    renamed = {done["digest"]: old["digest"]}
    for name in ("fine-tune", "evaluate", "figures"):
        m = tiny_run / ".stages" / f"{name}.json"
        d = json.loads(m.read_text())
        d["inputs"]["after"] = [renamed.get(x, x) for x in d["inputs"]["after"]]
        renamed[d["digest"]] = d["digest"] = Stage(name, d["inputs"], [], lambda: None).digest()
        m.write_text(json.dumps(d))
    assert len(set(renamed.values()) - set(renamed)) == 4  # every later digest differs from today's
    capsys.readouterr()
    assert main(["run", "--config", "tiny", "--out", str(tiny_run)]) == 0
    report = json.loads((tiny_run / "report.json").read_text())
    assert all(s["skipped"] for s in report["stages"].values()), report["stages"]
    assert "[brains + cache] up to date, skipped" in capsys.readouterr().out
    assert compatible({"a": 1}, {"a": 1, "new": False}) and compatible({"a": [1]}, {"a": [1], "new": []})
    assert not compatible({"a": 1}, {"a": 1, "new": True}) and not compatible({"a": 1}, {"a": 2})
    assert not compatible({"a": 1, "gone": 0}, {"a": 1})


# R2R on the hand-made root: scanA paths whose end lies 2 m from another's start, so that the zero-shot
# stage's R4R val_unseen has joins (tests/tinyroot.py: a3 a4 a5 above a0 a1 a2, 2 m apart).
R2R_VAL_UNSEEN = [
    {
        "path_id": 20,
        "scan": "scanA",
        "path": ["a0", "a1", "a2"],
        "heading": 1.57,
        "distance": 4.0,
        "instructions": ["Walk through the kitchen into the hallway and stop."],
    },
    {
        "path_id": 21,
        "scan": "scanA",
        "path": ["a5", "a4", "a3"],
        "heading": 4.71,
        "distance": 4.0,
        "instructions": ["Leave the bathroom, cross the bedroom and stop by the lamp."],
    },
    {
        "path_id": 22,
        "scan": "scanB",
        "path": ["b3", "b2", "b1"],
        "heading": 3.14,
        "distance": 4.47,
        "instructions": ["Go down the stairs and stop by the sofa."],
    },
]


@pytest.fixture(scope="module")
def r2r_run(tmp_path_factory):
    from tinyroot import make_tiny_root

    root = make_tiny_root(tmp_path_factory.mktemp("r2r") / "root")
    (root / "annotations" / "R2R_val_unseen.json").write_text(json.dumps(R2R_VAL_UNSEEN))
    out = root.parent / "run"
    assert main(["run", "--root", str(root), "--dataset", "R2R", "--config", "tiny", "--out", str(out)]) == 0
    return out


def test_r2r_pipeline_zero_shot_and_step_cost(r2r_run):
    report = json.loads((r2r_run / "report.json").read_text())
    assert tuple(report["stages"]) == (*STAGES[1:7], "zero-shot", "figures")
    zs = report["zero_shot"]
    assert tuple(zs) == ("REVERIE", "R4R") and tuple(zs["R4R"]) == ("random", "baseline", "ATD", "shortest")
    # the shortest agent walks to the goal: REVERIE success (object visible there) and R4R SR are 100
    assert zs["REVERIE"]["shortest"]["SR"] == 100.0 and zs["R4R"]["shortest"]["SR"] == 100.0
    r4r = json.loads((r2r_run.parent / "root" / "annotations" / "R4R_val_unseen.json").read_text())
    assert zs["R4R"]["ATD"]["episodes"] == sum(len(r["instructions"]) for r in r4r) > 0
    assert {"nDTW", "sDTW", "CLS"} <= set(zs["R4R"]["ATD"])
    for ds in ("REVERIE", "R4R"):
        assert (r2r_run / "zero_shot" / ds / "ATD_val_unseen.json").is_file()
    cost = report["step_cost"]
    assert cost["baseline"]["s_per_iter"] > 0 and cost["ATD"]["s_per_iter"] > 0
    assert cost["ratio"] == pytest.approx(cost["ATD"]["s_per_iter"] / cost["baseline"]["s_per_iter"])
    md = (r2r_run / "report.md").read_text()
    assert "## Zero-shot on val_unseen (trained on R2R)" in md and "| ATD |" in md and "## Stage 2 step cost" in md
