"""The greedy reference agent: runs on a tiny SYN world and on the hand-made root, deterministic, valid moves."""

from __future__ import annotations

import math

import pytest

from textdreamer.agents.base import run_agent
from textdreamer.agents.greedy import first_turn, instruction_words, turn_ok, words
from textdreamer.agents.registry import agent_names, make_agent
from textdreamer.cli import main
from textdreamer.data.root import DatasetRoot


@pytest.fixture(scope="module")
def syn_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("greedy") / "syn"
    assert main(["world", "generate", "--out", str(out), "--config", "tiny", "--no-progress"]) == 0
    return DatasetRoot(out)


def test_registered():
    assert "greedy" in agent_names()


def test_words_and_turns():
    seq, goal = instruction_words(
        "Turn left and exit the kitchen. Walk past the red sofas and stop next to the white fridge."
    )
    assert "kitchen" not in seq and seq == ["red", "sofa", "white", "fridge"] and goal == {"fridge"}
    assert words("A couch in the Hallway") == ["sofa", "hallway"]
    assert first_turn("Make a u-turn and walk") == "around" and first_turn("Turn slightly right, go") == "right"
    assert first_turn("Walk into the hall. Then turn left") is None
    assert turn_ok("left", -math.pi / 2) and not turn_ok("left", math.pi / 2) and turn_ok("around", math.pi)
    assert turn_ok(None, 0.0)


def test_greedy_runs_is_deterministic_and_moves_on_edges(syn_root):
    eps = syn_root.episodes("SYN", "val_unseen")
    a = run_agent(make_agent("greedy", syn_root), syn_root, eps, batch_size=7, progress=False)
    b = run_agent(make_agent("greedy", syn_root, seed=5), syn_root, list(reversed(eps)), batch_size=64, progress=False)
    assert a == {k: b[k] for k in a}  # no randomness, independent of batching and order
    moved = 0
    for ep in eps:
        traj = [s[0] for s in a[ep.instr_id]]
        g = syn_root.graph(ep.scan)
        assert traj[0] == ep.start and len(traj) <= 1 + 7
        assert len(set(traj)) == len(traj)  # never revisits
        assert all(g.is_edge(u, v) for u, v in zip(traj[:-1], traj[1:]))
        moved += len(traj) > 1
    assert moved == len(eps)


def test_greedy_on_the_hand_made_root(tiny_root):
    root = DatasetRoot(tiny_root)
    eps = root.episodes("R2R", "val_unseen")
    out = run_agent(make_agent("greedy", root), root, eps, progress=False)
    assert set(out) == {e.instr_id for e in eps}


def test_greedy_eval_cli(syn_root, tmp_path, capsys):
    rc = main(
        [
            "eval",
            "--root",
            str(syn_root.path),
            "--dataset",
            "SYN",
            "--split",
            "val_seen",
            "--agent",
            "greedy",
            "--json",
            "--out",
            str(tmp_path / "lb.json"),
        ]
    )
    assert rc == 0 and '"SR"' in capsys.readouterr().out
