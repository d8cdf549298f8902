"""textdreamer explain: a trained policy's decisions on a custom instruction, with its brains' texts."""

from __future__ import annotations

import json
import re
import shutil
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch

from atdfixture import atd_and_baseline_runs, one_torch_thread
from textdreamer.agents.describe import Describer
from textdreamer.agents.explain import custom_episode, step_details, trace_episode
from textdreamer.agents.policy import PolicyAgent, decode_batch, load_policy_agent
from textdreamer.agents.registry import make_agent
from textdreamer.brains.directions import candidates
from textdreamer.brains.labels import CaptionTeacher, labels_path, read_labels
from textdreamer.cli import main
from textdreamer.commands.world import world_config
from textdreamer.data.root import DatasetRoot
from textdreamer.data.views import ViewText
from textdreamer.env.graph_env import NavBatchEnv
from textdreamer.errors import DataError
from textdreamer.world.generate import generate_world
from tinyroot import ROOM

INSTR = "Walk through the kitchen and stop in the bathroom."
NAME = r"[a-z ]+ \([a-z]\d\)"  # a tiny-root viewpoint by what it is: "kitchen (a0)"
STEP = re.compile(
    rf"^step (\d+): at ({NAME}) \(heading \d+ deg\): "
    rf"(STOP|-> ({NAME})(?: \(\d+ hops\))?)\s+P\(STOP\)=([0-9.]+)$"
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
    assert steps[0][1].group(2) == "kitchen (a0)" and steps[-1][1].group(3) == "STOP"
    for (k, m), nxt in zip(steps, steps[1:] + [(None, None)]):
        assert 0.0 <= float(m.group(5)) <= 1.0
        what = [line[:21] for line in lines[k + 1 : k + 6]]
        assert what == [
            f"  {w + ':':<19}" for w in ("candidates", "state", "state label", "imagination", "imagination label")
        ]
        cands = lines[k + 1][21:].split(", ")  # named by room, e.g. "ahead → bedroom (a3)"
        assert cands and all(re.fullmatch(rf"(ahead|left|right|behind|up|down) → {NAME}", c) for c in cands)
        assert lines[k + 3][21:] == "(none: a custom instruction has no ground-truth path)"
        label = lines[k + 5][21:]  # the candidates' captions, in the candidates' order
        assert [part.split(":")[0] for part in label.split("; ")] == [c.split(" → ")[0] for c in cands]
        assert all(re.search(r"(kitchen|hallway|bedroom|bathroom) with", part) for part in label.split("; "))
        if nxt[1] is not None:  # the chosen node is where the next decision is made
            assert m.group(4) == nxt[1].group(2)
    assert re.fullmatch(rf"end: {NAME}, viewpoint a\d, after \d+ decisions.*", lines[-2])
    assert lines[-1] == f"wrote {png}"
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


def test_trace_on_the_ground_truth_path_has_the_labels(runs):
    """Decisions on an episode's ground-truth path carry the collected state label of that path step;
    every decision carries the imagination label (the candidates' captions) and names, not ids."""
    root, atd, _ = runs
    agent = load_policy_agent(atd, root)
    ep = root.episodes("R2R", "val_unseen")[0]
    trace = trace_episode(agent, root, ep, dataset="R2R")
    agent.brains.close()
    labels = {
        r["step"]: r["target"]
        for r in read_labels(labels_path(root, "state", "val_unseen"))
        if r["instr_id"] == ep.instr_id
    }
    teacher = CaptionTeacher(root, ViewText(root))
    assert trace.steps[0].on_path and trace.steps[0].state_label == labels[0] and labels[0].startswith("done: ")
    moves = [vp for k, (vp, _, _) in enumerate(trace.trajectory) if k == 0 or vp != trace.trajectory[k - 1][0]]
    for s in trace.steps:
        assert s.on_path == (moves[: s.path_index + 1] == ep.path[: s.path_index + 1])
        assert s.state_label == (labels[s.path_index] if s.on_path else None)
        assert s.imagination_label == teacher.target(ep.scan, s.candidates)
        assert s.name == f"{ROOM[s.viewpoint]} ({s.viewpoint})"
        assert s.candidate_names == [f"{w} → {ROOM[vp]} ({vp})" for vp, w in s.candidates]
    lines = step_details(trace, trace.steps[0])
    assert lines[1][0] == "state" and lines[2] == ("state label", labels[0])
    off = next((s for s in trace.steps if not s.on_path), None)
    if off is not None:
        assert dict(step_details(trace, off))["state label"] == "(none: off the ground-truth path)"


def test_describer_names_syn_viewpoints_by_room_type(tmp_path):
    """SYN: the room type of rooms.json (the room id where a house has two of a type) and 4 id characters."""
    syn = DatasetRoot(generate_world(tmp_path / "syn", world_config("tiny", []), progress=False))
    for scan, info in list(syn.rooms.items())[:2]:
        describe = Describer(syn)
        for vp, v in info["viewpoints"].items():
            name = describe.name(scan, vp)
            assert name.startswith(v["type"]) and name.endswith(f"(…{vp[-4:]})") and vp not in name
            twins = [r for r in info["rooms"].values() if r["type"] == v["type"]]
            assert (v["room"] is not None and v["room"] in name) == (len(twins) > 1 and v["room"] is not None)


def test_describer_names_real_viewpoints_by_their_captions(tmp_path, real_root):
    """Real Matterport3D (no region labels here): the room its captions name; no captions: 'viewpoint'."""
    real = DatasetRoot(real_root)
    ep = real.episodes("R2R", "val_unseen")[0]
    describe = Describer(real)
    cands = candidates(real.graph(ep.scan), ep.start, ep.heading)
    names = describe.candidates(ep.scan, ep.start, cands)
    assert len(names) == len(cands) and all(re.fullmatch(r"[a-z]+ → [a-z ]+ \(…\w{4}\)", n) for n in names)
    assert describe.name(ep.scan, None) == "STOP"
    bare = tmp_path / "bare"
    (bare / "connectivity").mkdir(parents=True)
    shutil.copy(real_root / "connectivity" / f"{ep.scan}_connectivity.json", bare / "connectivity")
    assert Describer(DatasetRoot(bare)).what(ep.scan, ep.start) == "viewpoint"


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
    "scan,start,name",
    [
        ("scanA", "nowhere", "scanA_connectivity.json: nowhere: not a viewpoint of scan scanA"),
        ("scanZ", "a0", "scans.txt: scanZ: unknown scan"),
        ("scanA", "aX", "scanA_connectivity.json: aX: not a viewpoint of scan scanA"),  # an excluded one
    ],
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
    with pytest.raises(DataError, match=re.escape(name)):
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
    # the brains, cache and LM the trained run named are moved away: the export holds what it needs
    pc = json.loads((atd / "run.json").read_text())["config"]["policy"]
    lm = json.loads((Path(pc["state_brain"]) / "state.json").read_text())["lm"]
    with _moved_away(pc["state_brain"], pc["imagination_brain"], pc["brain_cache"], lm):
        _evaluates_and_explains(root, moved, capsys)


@contextmanager
def _moved_away(*paths):
    """Rename each (non-empty) path to ``NAME.away`` for the block, and back after it."""
    outside = [Path(p) for p in paths if p]
    for p in outside:
        p.rename(p.with_name(p.name + ".away"))
    try:
        yield
    finally:
        for p in outside:
            p.with_name(p.name + ".away").rename(p)


def _evaluates_and_explains(root, run, capsys) -> None:
    capsys.readouterr()
    evaluate = ["eval", "--root", str(root.path), "--dataset", "R2R", "--split", "val_seen", "--agent", str(run)]
    assert main(evaluate) == 0
    capsys.readouterr()
    assert _explain(root, run) == 0
    assert _steps(capsys.readouterr().out.splitlines())


def test_trained_atd_run_moves_and_still_evaluates_explains_and_resumes(runs, tmp_path, capsys):
    """A trained ATD run directory (policy train --out, not exported) carries copies of its brains:
    moved elsewhere, with the brains folders and the cache its config names moved away, it evaluates,
    explains and resumes."""
    import shutil

    root, atd, _ = runs
    moved = tmp_path / "elsewhere" / "atd"
    shutil.copytree(atd, moved)
    pc = json.loads((atd / "run.json").read_text())["config"]["policy"]
    for kind in ("state", "imagination"):
        copy = json.loads((moved / "brains" / kind / "state.json").read_text())
        assert copy["best"] == json.loads((Path(pc[f"{kind}_brain"]) / "state.json").read_text())["best"]
        assert (moved / "brains" / kind / copy["best"]["file"]).is_file() and Path(copy["lm"]).is_absolute()
    with _moved_away(pc["state_brain"], pc["imagination_brain"], pc["brain_cache"]):
        _evaluates_and_explains(root, moved, capsys)
        resume = ["policy", "train", "--root", str(root.path), "--dataset", "R2R", "--config", "tiny", "--quiet"]
        assert main([*resume, "--out", str(moved), "--resume", "train.iterations=3", *atd_overrides_of(pc)]) == 0
        assert json.loads((moved / "checkpoints.json").read_text())["last"].endswith("0003")


def atd_overrides_of(pc: dict) -> list[str]:
    """The policy overrides an ATD run of the fixture was trained with (its brains and their cache)."""
    return [f"policy.{k}={pc[k]}" for k in ("brains", "state_brain", "imagination_brain", "brain_cache")]
