"""Figures: SGCA attention maps (Fig. 3), SR/SPL curves (Fig. 4), episode plot with the brains' texts."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest

from atdfixture import atd_and_baseline_runs, one_torch_thread
from textdreamer.agents.explain import trace_episode
from textdreamer.agents.policy import load_policy_agent
from textdreamer.cli import main
from textdreamer.errors import ConfigError, DataError
from textdreamer.viz import episode as episode_module
from textdreamer.viz.episode import plot_trace, run_episode, step_text_lines
from textdreamer.viz.figures import (
    AttentionMaps,
    StepAttention,
    attention_maps,
    attention_title,
    plot_attention,
    plot_curves,
    prompt_token_groups,
    state_steering,
    swap_state,
    val_curves,
)
from tinyroot import ROOM

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(root, ATD run with 2 SGCA layers, baseline run), each trained 2 iterations on tiny brains whose
    prompts fit whole (the tiny preset's 96 tokens cut the tiny LM's spelled-out system prompt)."""
    with one_torch_thread():
        yield atd_and_baseline_runs(
            tmp_path_factory.mktemp("figures"), "policy.sgca_layers=2", brain_extra=("brain.max_prompt_tokens=320",)
        )


def test_attention_maps_per_layer_rows_normalised_and_labelled(runs, tmp_path):
    root, atd, _ = runs
    maps = attention_maps(atd, root, "R2R", "val_unseen", "4_0", [1, 0])
    ep = next(e for e in root.episodes("R2R", "val_unseen") if e.instr_id == "4_0")
    assert [s.step for s in maps.steps] == [0, 1] and maps.row_kind == "state" and maps.col_kind == "imagination"
    for s in maps.steps:
        assert len(s.layers) == 2
        nq, mk = s.layers[0].shape
        assert all(a.shape == (nq, mk) for a in s.layers)
        for a in s.layers:
            assert np.allclose(a.sum(1), 1.0, atol=1e-5) and (a >= 0).all()
        assert len(s.rows) == nq and len(s.cols) == mk
        t = f"t{s.step} "  # rows: the step and the state token (tiny brains: 4 queries, then the prompt)
        assert s.rows[:4] == [t + q for q in ("q0", "q1", "q2", "q3")] and s.cols[0] == "q0"
        assert s.rows[-1] == t + "</s>" and s.cols[-1] == "</s>"  # the prompt's tokens grouped: words, parts
        assert re.fullmatch(t + r"\[system prompt: \d+ tokens\]", s.rows[4]) and s.cols[4] != s.rows[4][3:]
        assert re.fullmatch(r"\[system prompt: \d+ tokens\]", s.cols[4])  # the brains' system prompts differ
        assert (
            s.rows[5:-2] == [t + w for w in ep.instruction.split()]
            and s.cols[5 : len(s.rows) - 2] == ep.instruction.split()
        )
        assert re.fullmatch(t + r"\[task prompt: \d+ tokens\]", s.rows[-2])
        named = [c for c in s.cols if " → " in c]  # the candidates' direction words, by what they lead to
        assert named and all(c.endswith(f"{ROOM[c[-3:-1]]} ({c[-3:-1]})") for c in named)
        assert s.name == f"{ROOM[s.name[-3:-1]]} ({s.name[-3:-1]})"
    trace = run_episode(root, atd, root.episodes("R2R", "val_unseen")[0])
    for s in maps.steps:
        assert {c for c in s.cols if " → " in c} == set(trace.steps[s.step].candidate_names)
        assert 0.0 <= s.row_difference(0) <= 1.0
    for s, other in zip(maps.steps, (1, 0)):  # the counterfactual: the other step's state on these keys
        assert s.swapped_from == other and len(s.swapped) == 2 and s.swapped_rows[0] == f"t{other} q0"
        assert all(a.shape == (len(s.swapped_rows), len(s.cols)) for a in s.swapped)
        assert all(np.allclose(a.sum(1), 1.0, atol=1e-5) for a in s.swapped)
        assert 0.0 <= s.steering <= 1.0
    title = attention_title(maps, 200)
    assert "max row difference" in title and "max difference between steps" in title
    assert (
        f"state steering (a step's keys with another step's state, mean query row) {max(s.steering for s in maps.steps):.3f}"
        in title
    )
    out = plot_attention(maps, tmp_path / "attn.png")
    assert out.read_bytes()[:8] == PNG
    attention = ["plot", "attention", "--run", str(atd), "--root", str(root.path), "--dataset", "R2R"]
    assert main([*attention, "--instr-id", "4_0", "--out", str(tmp_path / "cli.png")]) == 0  # the first 4 steps
    assert (tmp_path / "cli.png").read_bytes()[:8] == PNG
    assert main([*attention, "--instr-id", "4_0", "--step", "0", "--out", str(tmp_path / "one.png")]) == 0
    assert (tmp_path / "one.png").read_bytes()[:8] == PNG


def test_a_long_system_prompt_gives_way_to_the_instruction_and_candidates(runs):
    """With the tiny preset's 96 prompt tokens the tiny LM's spelled-out system prompt alone fills the
    budget: its start is cut so that the instruction and the candidates still reach the LM. Only a budget
    too small for them is noted in the figure."""
    root, atd, _ = runs
    agent = load_policy_agent(atd, root)
    ob = trace_episode(agent, root, root.episodes("R2R", "val_unseen")[0], texts=False).observations[0]
    brain = agent.brains.brains["imagination"]
    labels, of, note = prompt_token_groups(brain, agent.brains.observer, ob)
    assert note is None and {"ahead", "right"} <= set(labels)  # a0 at heading 0: ahead a3, right a1
    assert len(of) == brain.num_queries + len(brain.prompt_tokens(ob.instruction, ["ahead", "right"]))
    full = brain.prompt_tokens(ob.instruction, ["ahead", "right"])
    brain.cfg.max_prompt_tokens = 96
    cut = brain.prompt_tokens(ob.instruction, ["ahead", "right"])
    labels, of, note = prompt_token_groups(brain, agent.brains.observer, ob)
    assert note is None and {"ahead", "right"} <= set(labels) and len(of) == 4 + 96
    assert len(cut) == 96 and [t for t in cut if t.part > 0] == [t for t in full if t.part > 0]
    n_system = sum(t.part == 0 for t in full)
    assert [t.text for t in cut if t.part == 0] == [t.text for t in full if t.part == 0][
        n_system - (96 - len(full) + n_system) :
    ]
    brain.cfg.max_prompt_tokens = 6  # not even the instruction fits: the end is cut, and the figure says so
    labels, of, note = prompt_token_groups(brain, agent.brains.observer, ob)
    agent.brains.close()
    assert note == "the imagination prompt is cut at brain.max_prompt_tokens=6: no candidates token reaches its LM"
    maps = AttentionMaps([], "state", "imagination", "4_0", "Go.", [note])
    maps.steps = [StepAttention(0, "a", "STOP", 0.5, [np.eye(2, dtype=np.float32)], ["t0 q0"] * 2, ["q0"] * 2)]
    assert "The imagination prompt is cut at brain.max_prompt_tokens=6" in attention_title(maps, 500)


def test_a_steps_own_state_swapped_in_gives_its_own_attention_and_another_state_its_own_change(runs):
    """swap_state recombines SGCA's recorded inputs: a step's own state on its own keys reproduces the
    attention the policy computed; state_steering is the largest change of the mean query row."""
    root, atd, _ = runs
    agent = load_policy_agent(atd, root)
    try:
        trace = trace_episode(agent, root, root.episodes("R2R", "val_unseen")[0], texts=False)
        s0, s1 = trace.steps[0], trace.steps[1]
        own = swap_state(agent.model.injection, s0.sgca_inputs, s0.sgca_inputs)
        assert all(np.allclose(a, b, atol=1e-6) for a, b in zip(own, s0.attentions))
        assert state_steering(s0.attentions, own) < 1e-6
        other = swap_state(agent.model.injection, s1.sgca_inputs, s0.sgca_inputs)
        assert [a.shape for a in other] == [(s1.attentions[0].shape[0], s0.attentions[0].shape[1])] * 2
        want = max(float(np.abs(a.mean(0) - b.mean(0)).max()) for a, b in zip(s0.attentions, other))
        assert state_steering(s0.attentions, other) == pytest.approx(want)
    finally:
        agent.brains.close()
    a = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]], dtype=np.float32)  # by hand: mean rows 0.5 / 0.5
    b = np.array([[0.9, 0.1]], dtype=np.float32)
    assert state_steering([a], [b]) == pytest.approx(0.4)
    assert state_steering([a], [b], own_rows=np.array([True, False, False])) == pytest.approx(0.1)


def test_attention_title_says_when_every_row_is_identical():
    same = np.full((3, 4), 0.25, dtype=np.float32)
    step = StepAttention(0, "kitchen (a0)", "STOP", 0.9, [same, same], ["t0 q0"] * 3, ["q0"] * 4)
    maps = AttentionMaps([step, replace(step, step=1)], "state", "imagination", "4_0", "Go.")
    title = attention_title(maps, 300)
    assert "max row difference 0.000 (every row identical)" in title
    assert "max difference between steps (shared tokens) 0.000 (identical)" in title
    steered = [replace(step, steering=0.0), replace(step, step=1, steering=0.0)]
    assert "mean query row) 0.000 (none: the state does not change what is attended)" in attention_title(
        AttentionMaps(steered, "state", "imagination", "4_0", "Go."), 400
    )
    varied = StepAttention(0, "kitchen (a0)", "STOP", 0.9, [np.eye(3, 4, dtype=np.float32)], ["t0 q0"] * 3, ["q0"] * 4)
    assert varied.row_difference(0) == 1.0
    assert "identical" not in attention_title(AttentionMaps([varied], "state", "imagination", "4_0", "Go."), 300)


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


def test_episode_plot_of_an_atd_run_has_the_texts(runs, tmp_path, monkeypatch):
    root, atd, base = runs
    ep = root.episodes("R2R", "val_unseen")[0]
    trace = run_episode(root, atd, ep, "R2R")
    lines = step_text_lines(trace, width=60)
    heads = [line for line, header in lines if header and line[0].isdigit()]
    assert len(heads) == len(trace.steps) and heads[-1].split("->")[1].split()[0] == "STOP"
    assert heads[0].startswith("0: kitchen (a0) -> ")  # viewpoints by what they are
    for what in ("candidates", "state", "state label", "imagination", "imagination label"):
        assert sum(line.startswith(f"  {what}:") for line, _ in lines) == len(trace.steps)
    label = [line for line, _ in lines if line.startswith("  state label:")][0]
    assert label.split(": ", 1)[1] in trace.steps[0].state_label and trace.steps[0].state_label.startswith("done: ")
    assert all(len(line) <= 60 for line, _ in lines)
    assert run_episode(root, base, ep).steps[0].state is None
    figs = []  # the figure drawn, kept open: every text lies inside it and the panel right of the maps
    monkeypatch.setattr(episode_module.plt, "close", figs.append)
    plot_trace(root, trace, tmp_path / "kept.png", title="a title " * 12)
    fig = figs[0]
    renderer = fig.canvas.get_renderer()
    texts = [t for ax in fig.axes for t in ax.texts] + fig.texts
    assert len(texts) > len(lines)
    for t in texts:
        box = t.get_window_extent(renderer)
        assert 0 <= box.x0 and box.x1 <= fig.bbox.x1 and 0 <= box.y0 and box.y1 <= fig.bbox.y1, t.get_text()
    *maps, panel = fig.axes
    assert all(m.get_position().x1 < panel.get_position().x0 for m in maps)
    monkeypatch.undo()
    episode_module.plt.close(fig)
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
