"""textdreamer explain: a trained policy's decisions on a custom instruction, with its brains' texts."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from atdfixture import atd_and_baseline_runs, one_torch_thread
from textdreamer.agents.explain import custom_episode, trace_episode
from textdreamer.agents.policy import PolicyAgent, decode_batch, load_policy_agent
from textdreamer.agents.registry import make_agent
from textdreamer.cli import main
from textdreamer.data.root import DatasetRoot
from textdreamer.env.graph_env import NavBatchEnv
from textdreamer.errors import DataError

INSTR = "Walk through the kitchen and stop in the bathroom."
STEP = re.compile(
    r"^step (\d+): at (\S+) \(heading \d+ deg\): "
    r"(STOP|-> (\S+)(?: \(\d+ hops\))?)\s+P\(STOP\)=([0-9.]+)$"
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(root, ATD run, baseline run): tiny brains and two policies trained 2 iterations."""
    with one_torch_thread():
        yield atd_and_baseline_runs(tmp_path_factory.mktemp("explain"))


def _explain(root, run, *extra):
    return main(
        [
            "explain",
            "--run",
            str(run),
            "--root",
            str(root.path),
            "--scan",
            "scanA",
            "--start",
            "a0",
            "--instruction",
            INSTR,
            "--heading",
            "1.57",
            *extra,
        ]
    )


def _steps(lines):
    return [(k, STEP.match(line)) for k, line in enumerate(lines) if STEP.match(line)]


def test_explain_atd_prints_decisions_texts_and_plots(runs, tmp_path, capsys):
    root, atd, _ = runs
    png = tmp_path / "explain.png"
    capsys.readouterr()
    assert _explain(root, atd, "--plot", str(png)) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "policy.brains=both" in lines[0] and lines[1] == f"instruction: {INSTR}"
    steps = _steps(lines)
    assert steps and [int(m.group(1)) for _, m in steps] == list(range(len(steps)))
    assert steps[0][1].group(2) == "a0" and steps[-1][1].group(3) == "STOP"
    for (k, m), nxt in zip(steps, steps[1:] + [(None, None)]):
        assert 0.0 <= float(m.group(5)) <= 1.0
        assert lines[k + 1].startswith("  candidates: ") and lines[k + 2].startswith("  state: ")
        assert lines[k + 3].startswith("  imagination: ")
        if nxt[1] is not None:  # the chosen node is where the next decision is made
            assert m.group(4) == nxt[1].group(2)
    assert lines[-2].startswith("end: ") and lines[-1] == f"wrote {png}"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_trace_matches_greedy_eval_decoding(runs):
    root, atd, _ = runs
    agent = load_policy_agent(atd, root)
    ep = custom_episode(root, "scanA", "a3", "Leave the bedroom and stop at the toilet.", 1.57)
    trace = trace_episode(agent, root, ep)
    ref = decode_batch(
        agent.model, NavBatchEnv(root, agent.features, max_steps=None), [ep], agent.texts, agent.cfg, agent.brains
    )[ep.instr_id]
    assert trace.trajectory == ref  # explain decodes exactly as eval does
    assert len(trace.steps) == len(trace.graph_map.visit_order) <= agent.cfg.max_steps
    texts = agent.brains.generate(trace.observations)  # the brains' own text for the recorded observations
    assert [s.state for s in trace.steps] == texts["state"] and [s.imagination for s in trace.steps] == texts[
        "imagination"
    ]
    assert all(len(s.attentions) == agent.cfg.sgca_layers for s in trace.steps)
    assert [s.choice for s in trace.steps[:-1]] == [s.viewpoint for s in trace.steps[1:]]
    assert trace.steps[-1].choice is None
    short = trace_episode(agent, root, ep, texts=False, max_steps=1)
    assert len(short.steps) == 1 and short.steps[0].state is None and short.steps[0].choice is None
    agent.brains.close()


def test_save_pretrained_holds_the_brains_and_decodes_the_same(runs, tmp_path):
    """A saved ATD agent carries its brains' weights, cache and LM: with the directories its config
    named moved away it loads (from_pretrained, make_agent) and decodes as the original did."""
    root, atd, _ = runs
    agent = load_policy_agent(atd, root)
    ep = custom_episode(root, "scanA", "a3", "Leave the bedroom and stop at the toilet.", 1.57)
    ref = agent.decode(NavBatchEnv(root, agent.features, max_steps=None), [ep])
    saved = agent.save_pretrained(tmp_path / "agent", cache=True, note="test")
    agent.brains.close()
    meta = json.loads((saved / "meta.json").read_text())
    assert meta["note"] == "test" and meta["pretrained"]["state_brain"] == "brains/state"
    best = json.loads((saved / "brains" / "imagination" / "state.json").read_text())["best"]["file"]
    assert (saved / "brains" / "cache.h5").is_file() and (saved / "brains" / "imagination" / best).is_file()
    lm = json.loads((Path(agent.cfg.state_brain) / "state.json").read_text())["lm"]
    outside = [Path(p) for p in (agent.cfg.state_brain, agent.cfg.imagination_brain, agent.cfg.brain_cache, lm)]
    for p in outside:
        p.rename(p.with_name(p.name + ".away"))
    try:
        loaded = PolicyAgent.from_pretrained(saved, root)
        assert all(Path(getattr(loaded.cfg, k)).is_relative_to(saved) for k in ("state_brain", "brain_cache"))
        assert loaded.decode(NavBatchEnv(root, loaded.features, max_steps=None), [ep]) == ref
        weights = agent.model.state_dict()
        assert all(torch.equal(weights[k], v) for k, v in loaded.model.state_dict().items())
        loaded.brains.close()
        again = make_agent(str(saved), root)
        assert again.rollout(NavBatchEnv(root, again.features, max_steps=None), [ep]) == ref
        again.brains.close()
    finally:
        for p in outside:
            p.with_name(p.name + ".away").rename(p)


def test_explain_baseline_has_no_brains(runs, capsys):
    root, _, base = runs
    capsys.readouterr()
    assert _explain(root, base, "--max-steps", "3") == 0
    lines = capsys.readouterr().out.splitlines()
    assert any("has no brains" in line for line in lines)
    assert 1 <= len(_steps(lines)) <= 3
    assert not any(line.startswith(("  state:", "  imagination:", "  candidates:")) for line in lines)


@pytest.mark.parametrize(
    "scan,start,name", [("scanA", "nowhere", "nowhere"), ("scanZ", "a0", "scanZ"), ("scanA", "aX", "aX")]
)
def test_explain_bad_scan_or_viewpoint(runs, capsys, scan, start, name):
    root, atd, _ = runs
    capsys.readouterr()
    rc = main(
        [
            "explain",
            "--run",
            str(atd),
            "--root",
            str(root.path),
            "--scan",
            scan,
            "--start",
            start,
            "--instruction",
            INSTR,
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and name in err[0] and err[0].startswith("textdreamer: error:")
    with pytest.raises(DataError):
        custom_episode(DatasetRoot(root.path), scan, start, INSTR)


def test_exported_baseline_moves_and_still_evaluates_and_explains(runs, tmp_path, capsys):
    import shutil

    root, atd, base = runs
    assert main(["policy", "export", "--run", str(base), "--out", str(tmp_path / "m")]) == 0
    moved = tmp_path / "elsewhere" / "r2r-cap-baseline"
    moved.parent.mkdir()
    shutil.move(str(tmp_path / "m"), moved)
    assert not list(moved.rglob("optimizer.safetensors"))
    assert (
        main(
            [
                "eval",
                "--root",
                str(root.path),
                "--dataset",
                "R2R",
                "--split",
                "val_seen",
                "--agent",
                str(moved),
                "--json",
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert _explain(root, moved) == 0
    assert _steps(capsys.readouterr().out.splitlines())
    assert main(["policy", "export", "--run", str(atd), "--out", str(tmp_path / "a")]) == 2  # no --root
    assert "--root" in capsys.readouterr().err and not (tmp_path / "a").exists()
    export = ["policy", "export", "--run", str(atd), "--out", str(tmp_path / "a"), "--root", str(root.path)]
    assert main(export) == 0
    moved = tmp_path / "elsewhere" / "r2r-cap-atd"
    shutil.move(str(tmp_path / "a"), moved)
    assert (moved / "brains" / "state").is_dir() and (moved / "run.json").is_file()
    capsys.readouterr()
    assert (
        main(["eval", "--root", str(root.path), "--dataset", "R2R", "--split", "val_seen", "--agent", str(moved)]) == 0
    )
