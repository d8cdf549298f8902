"""Reference agents (shortest, random), the agent registry, and ``textdreamer eval`` end to end."""

from __future__ import annotations

import json
import math

import pytest

from textdreamer.agents import registry
from textdreamer.agents.base import Agent, run_agent
from textdreamer.agents.reference import RandomAgent, forward_neighbour
from textdreamer.agents.registry import make_agent, register_agent
from textdreamer.cli import main
from textdreamer.data.annotations import Episode
from textdreamer.data.root import DatasetRoot
from textdreamer.env.graph_env import NavBatchEnv
from textdreamer.errors import ConfigError
from textdreamer.eval import leaderboard, scorer

DEG = math.pi / 180


def ep(instr_id, scan, start, heading=0.0, goal=None):
    return Episode(
        instr_id=instr_id,
        scan=scan,
        path=[start] + ([goal] if goal else []),
        heading=heading,
        instruction="go",
        path_id=instr_id.split("_")[0],
        has_goal=goal is not None,
    )


def write_graph(root, scan, nodes: dict[str, tuple[float, float, float]], edges):
    """Write a hand-made scan in the connectivity format (all viewpoints included)."""
    (root / "connectivity").mkdir(parents=True, exist_ok=True)
    ids = list(nodes)
    linked = {v: {b for a, b in edges if a == v} | {a for a, b in edges if b == v} for v in ids}
    conn = [
        {
            "image_id": v,
            "pose": [1, 0, 0, nodes[v][0], 0, 1, 0, nodes[v][1], 0, 0, 1, nodes[v][2], 0, 0, 0, 1],
            "included": True,
            "height": 1.5,
            "unobstructed": [o in linked[v] for o in ids],
        }
        for v in ids
    ]
    (root / "connectivity" / f"{scan}_connectivity.json").write_text(json.dumps(conn))


def polar(heading_deg, dist=2.0, dz=0.0):
    return (dist * math.sin(heading_deg * DEG), dist * math.cos(heading_deg * DEG), dz)


@pytest.fixture
def hand_root(tmp_path):
    """``star``: a centre with neighbours at headings 20, 325, 90, 200 deg, one at 10 deg but 45 deg up,
    one straight above; ``corridor``: p0..p6 along +y, 2 m apart; ``lonely``: one isolated viewpoint."""
    root = tmp_path / "hand"
    star = {
        "c": (0.0, 0.0, 0.0),
        "n20": polar(20),
        "n325": polar(325),
        "n90": polar(90),
        "n200": polar(200),
        "n10up": polar(10, dz=2.0),
        "above": (0.0, 0.0, 3.0),
    }
    write_graph(root, "star", star, [("c", v) for v in star if v != "c"])
    write_graph(
        root, "corridor", {f"p{k}": (0.0, 2.0 * k, 0.0) for k in range(7)}, [(f"p{k}", f"p{k + 1}") for k in range(6)]
    )
    write_graph(root, "lonely", {"x": (0.0, 0.0, 0.0)}, [])
    return DatasetRoot(root)


# ---- shortest ---------------------------------------------------------------------------------
@pytest.mark.parametrize("split", ["val_seen", "val_unseen", "train"])
def test_shortest_agent_scores_100(tiny_root, split):
    root = DatasetRoot(tiny_root)
    episodes = root.episodes("R2R", split)
    trajs = run_agent(make_agent("shortest", root), root, episodes, batch_size=2, progress=False)
    for e in episodes:
        assert [st[0] for st in trajs[e.instr_id]] == root.graph(e.scan).shortest_path(e.start, e.goal)
    summary, _ = scorer.score(root, "R2R", split, {k: [st[0] for st in t] for k, t in trajs.items()})
    assert (summary["SR"], summary["OSR"], summary["SPL"], summary["NE"]) == (100.0, 100.0, 100.0, 0.0)


def test_shortest_agent_refuses_test_split(tiny_root):
    root = DatasetRoot(tiny_root)
    with pytest.raises(ConfigError, match="6_0 has no goal"):
        run_agent(make_agent("shortest", root), root, root.episodes("R2R", "test"), progress=False)


# ---- random -----------------------------------------------------------------------------------
def test_forward_neighbour_rule(hand_root):
    tab = NavBatchEnv(hand_root).neighbours("star", "c")
    pick = lambda h, **kw: None if (j := forward_neighbour(tab, h * DEG, **kw)) is None else tab.viewpoints[j]  # noqa: E731
    assert pick(0) == "n20"  # n10up is closer in heading but 45 deg up: hypot(10, 45) > 20
    assert pick(330) == "n325"  # 5 deg off; n20 is 50 deg off: outside the 40 deg half-FOV
    assert pick(90) == "n90" and pick(200) == "n200"
    assert pick(145) is None  # n90 55 deg, n200 55 deg away: nothing in view ("above" never is)
    assert pick(160) == "n200"  # exactly 40 deg off: on the edge of the view
    assert pick(160, half_hfov=37.6 * DEG) is None
    assert forward_neighbour(NavBatchEnv(hand_root).neighbours("lonely", "x"), 0.0) is None


def test_random_agent_on_a_corridor(hand_root):
    agent = RandomAgent(hand_root, seed=3)
    eps = [ep(f"{k}_0", "corridor", "p0", heading=0.2) for k in range(40)]  # 0.2 rad snaps to 0 deg
    trajs = run_agent(agent, hand_root, eps, batch_size=7, progress=False)
    seen = set()
    for e in eps:
        n = agent.initial_turns(e.instr_id)
        seen.add(n)
        # in view from p0 only when the heading is within 40 deg of +y: n in {11, 0, 1}; otherwise the
        # agent keeps turning right until it faces 330 deg; then five forward moves keep that heading
        heading = {0: 0.0, 1: 30.0, 11: 330.0}.get(n, 330.0) * DEG
        assert trajs[e.instr_id] == [("p0", pytest.approx(0.2), 0.0)] + [
            (f"p{k}", pytest.approx(heading), 0.0) for k in range(1, 6)
        ]
    assert len(seen) >= 8 and seen <= set(range(12))


def test_random_agent_action_budget_and_dead_ends(hand_root):
    # facing away from the corridor (180 deg = heading step 6) with 8 actions in all: after n initial
    # turns the agent turns right k more times until p1 is in view (steps 11, 0, 1), then moves
    agent = RandomAgent(hand_root, seed=0, max_actions=8)
    eps = [ep(f"{k}_0", "corridor", "p0", heading=math.pi) for k in range(30)]
    trajs = run_agent(agent, hand_root, eps, progress=False)
    counts = set()
    for e in eps:
        n = agent.initial_turns(e.instr_id)
        step = (6 + n) % 12
        k = 0 if step in (11, 0, 1) else 11 - step
        moves = max(0, min(5, 8 - n - k))
        assert [st[0] for st in trajs[e.instr_id]] == [f"p{j}" for j in range(moves + 1)]
        counts.add(moves)
    assert {0, 3} <= counts
    lonely = run_agent(RandomAgent(hand_root, seed=0), hand_root, [ep("2_0", "lonely", "x")], progress=False)
    assert lonely["2_0"] == [("x", 0.0, 0.0)]
    # a dead end: the agent turns around and walks back (5 moves at most)
    end = run_agent(RandomAgent(hand_root, seed=1), hand_root, [ep("3_0", "corridor", "p5")], progress=False)
    vps = [st[0] for st in end["3_0"]]
    assert len(vps) == 6 and all(abs(int(a[1]) - int(b[1])) == 1 for a, b in zip(vps, vps[1:]))


def test_random_agent_is_seeded(tiny_root):
    root = DatasetRoot(tiny_root)
    eps = root.episodes("R2R", "train") + root.episodes("R2R", "val_unseen")
    many = [
        Episode(instr_id=f"{k}_0", scan=e.scan, path=e.path, heading=e.heading, instruction="go", path_id=str(k))
        for k, e in enumerate(eps * 10)
    ]
    run = lambda seed, bs: run_agent(make_agent("random", root, seed=seed), root, many, batch_size=bs, progress=False)  # noqa: E731
    a = run(0, 4)
    assert a == run(0, 4) == run(0, 50)  # reproducible, independent of batching
    assert a != run(1, 4)
    for t in a.values():
        assert len(t) <= 6 and all(isinstance(h, float) for _, h, _ in t)


# ---- registry ---------------------------------------------------------------------------------
def test_registry_is_open_and_rejects_unknown(tiny_root, tmp_path, monkeypatch):
    class StayAgent(Agent):
        name = "stay"

        def __init__(self, root, seed=0):
            self.seed = seed

        def rollout(self, env, episodes):
            env.reset(episodes)
            env.step([None] * len(episodes))
            return {e.instr_id: env.trajectories[e.instr_id] for e in episodes}

    monkeypatch.setitem(registry._REGISTRY, "stay", StayAgent)
    assert "stay" in registry.agent_names() and {"shortest", "random"} <= set(registry.agent_names())
    agent = make_agent("stay", tiny_root, seed=5)
    assert isinstance(agent, StayAgent) and agent.seed == 5
    with pytest.raises(ConfigError, match="not a reference agent .* and not a trained run directory"):
        make_agent("nope", tiny_root)
    # an existing directory is taken for a trained run: one without checkpoints is a one-line ConfigError
    with pytest.raises(ConfigError, match="not a checkpoint and not a run directory with checkpoints"):
        make_agent(str(tmp_path), tiny_root)
    with pytest.raises(ValueError, match="registered twice"):
        register_agent("stay")(lambda root, seed=0: None)


# ---- textdreamer eval -------------------------------------------------------------------------
KEYS = {"TL", "NE", "SR", "OSR", "SPL", "nDTW", "sDTW", "CLS", "episodes"}


def test_cli_eval_json_and_default_out(tiny_root, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["eval", "--root", str(tiny_root), "--split", "val_unseen", "--agent", "shortest", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == KEYS and out["SR"] == 100.0 and out["SPL"] == 100.0 and out["episodes"] == 3
    written = leaderboard.read_leaderboard(tmp_path / "runs" / "eval" / "R2R_val_unseen_shortest.json")
    assert set(written) == {"4_0", "4_1", "5_0"} and written["5_0"][0][0] == "b3"
    assert (
        main(
            [
                "eval",
                "--root",
                str(tiny_root),
                "--split",
                "val_seen",
                "--agent",
                "random",
                "--seed",
                "2",
                "--batch-size",
                "1",
                "--out",
                str(tmp_path / "r.json"),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "SR (%)" in text and (tmp_path / "r.json").is_file()


def test_cli_eval_test_split_writes_submission(tiny_root, tmp_path, capsys):
    sub = tmp_path / "sub.json"
    assert main(["eval", "--root", str(tiny_root), "--split", "test", "--agent", "random", "--out", str(sub)]) == 0
    assert str(sub) in capsys.readouterr().out
    written = leaderboard.read_leaderboard(sub)
    # the submission holds exactly the random agent's (seed 0) trajectories of the test split
    episodes = DatasetRoot(tiny_root).episodes("R2R", "test")
    want = run_agent(RandomAgent(DatasetRoot(tiny_root), seed=0), DatasetRoot(tiny_root), episodes, progress=False)
    assert list(written) == [ep.instr_id for ep in episodes] == ["6_0"]
    assert {k: [list(s) for s in t] for k, t in written.items()} == {k: [list(s) for s in t] for k, t in want.items()}
    traj = written["6_0"]
    g = DatasetRoot(tiny_root).graph("scanB")
    assert traj[0][0] == "b0" and all(a == b or g.is_edge(a, b) for (a, *_), (b, *_) in zip(traj, traj[1:]))


@pytest.mark.parametrize(
    "argv, what",
    [
        (["--agent", "nope"], "agent nope: not a reference agent"),
        (["--agent", "shortest", "--split", "test"], "has no goal"),
        (["--agent", "random", "--batch-size", "0"], "--batch-size must be >= 1"),
    ],
)
def test_cli_eval_errors_are_one_line(tiny_root, tmp_path, capsys, argv, what):
    args = ["eval", "--root", str(tiny_root), "--split", "val_seen", "--out", str(tmp_path / "x.json")] + argv
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert what in err and err.startswith("textdreamer: error:") and "\n" not in err


def test_reference_agents_on_real_data(real_root):
    """Shortest scores 100; random lands near the R2R paper's random row (val unseen SR 16.3, NE 9.23)."""
    root = DatasetRoot(real_root)
    eps = root.episodes("R2R", "val_unseen")

    def preds(name):
        trajs = run_agent(make_agent(name, root, seed=0), root, eps, batch_size=128, progress=False)
        return {k: [st[0] for st in t] for k, t in trajs.items()}

    oracle, _ = scorer.score(root, "R2R", "val_unseen", preds("shortest"))
    assert (oracle["SR"], oracle["OSR"], oracle["SPL"]) == (100.0, 100.0, 100.0)
    rand, _ = scorer.score(root, "R2R", "val_unseen", preds("random"))
    assert 13.0 < rand["SR"] < 19.5 and 8.5 < rand["NE"] < 10.0
