"""NavBatchEnv stepping, candidates, headings, trajectories, limits; teacher and PID."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from textdreamer.data.annotations import Episode
from textdreamer.data.connectivity import load_scan_graph
from textdreamer.data.root import DatasetRoot
from textdreamer.env.graph_env import InvalidAction, NavBatchEnv
from textdreamer.env.teacher import gt_next_hop, pid_target, pid_target_index, pid_target_masked


class FakeFeatures:
    """Dict-backed feature source: ``get(scan, vp) -> [36, D]``."""

    def __init__(self, root: DatasetRoot, dim: int = 8):
        rng = np.random.default_rng(0)
        self.table = {
            (s, vp): rng.standard_normal((36, dim)).astype(np.float32)
            for s in root.scans
            for vp in root.graph(s).viewpoints
        }
        self.calls = 0

    def get(self, scan, vp):
        self.calls += 1
        return self.table[(scan, vp)]


def ep(instr_id, scan, path, heading=0.0, has_goal=True):
    return Episode(
        instr_id=instr_id,
        scan=scan,
        path=list(path),
        heading=heading,
        instruction="go",
        path_id=instr_id.split("_")[0],
        has_goal=has_goal,
    )


@pytest.fixture
def root(tiny_root):
    return DatasetRoot(tiny_root)


def test_reset_candidates_and_angles(root):
    env = NavBatchEnv(root)
    (ob,) = env.reset([ep("1_0", "scanA", ["a0", "a1", "a2", "a5"], heading=math.pi / 2)])
    assert (ob.viewpoint, ob.t, ob.done, ob.elevation) == ("a0", 0, False, 0.0)
    assert ob.heading == pytest.approx(math.pi / 2)
    assert ob.view_feats is None and ob.angle_feats.shape == (36, 4)
    # a1 is east (+x: heading 90 deg), a3 is north (+y: heading 0)
    assert [c.viewpoint for c in ob.candidates] == ["a1", "a3"]
    a1, a3 = ob.candidates
    assert a1.heading == pytest.approx(math.pi / 2) and a1.rel_heading == pytest.approx(0.0)
    assert a3.heading == pytest.approx(0.0) and a3.rel_heading == pytest.approx(-math.pi / 2)
    assert (a1.view_index, a3.view_index) == (15, 12)  # elevation-0 row, headings 90 and 0 deg
    assert a1.distance == pytest.approx(2.0) and a1.rel_elevation == pytest.approx(0.0)
    # the view straight ahead (view 15: heading 90, elevation 0) has relative angles 0
    np.testing.assert_allclose(ob.angle_feats[15], [0, 1, 0, 1], atol=1e-6)
    np.testing.assert_allclose(ob.angle_feats[12], [-1, 0, 0, 1], atol=1e-6)  # 90 deg to the left
    assert env.trajectories == {"1_0": [("a0", pytest.approx(math.pi / 2), 0.0)]}


def test_step_faces_move_direction_and_records(root):
    feats = FakeFeatures(root)
    env = NavBatchEnv(root, features=feats)
    eps = [ep("1_0", "scanA", ["a0", "a1", "a2", "a5"]), ep("2_0", "scanB", ["b0", "b1", "b2", "b3"], heading=1.0)]
    env.reset(eps)
    obs = env.step(["a1", "b1"])
    assert [o.viewpoint for o in obs] == ["a1", "b1"] and [o.t for o in obs] == [1, 1]
    assert obs[0].heading == pytest.approx(math.pi / 2) and obs[1].heading == pytest.approx(0.0)
    np.testing.assert_array_equal(obs[0].view_feats, feats.table[("scanA", "a1")])
    obs = env.step(["a2", "b2"])
    b2 = obs[1]
    # b1 -> b2 climbs 1 m over 2 m: after the move the agent faces heading 0 with elevation 0
    assert (b2.heading, b2.elevation) == (pytest.approx(0.0), 0.0)
    back = next(c for c in b2.candidates if c.viewpoint == "b1")
    assert back.rel_heading == pytest.approx(-math.pi)
    assert back.elevation == pytest.approx(-math.atan2(1, 2))
    up = next(c for c in b2.candidates if c.viewpoint == "b3")
    assert up.elevation == pytest.approx(math.atan2(1, 2)) and up.view_index == 24  # upper row, heading 0
    obs = env.step([None, "b3"])
    assert obs[0].done and not obs[1].done
    obs = env.step(["a5", None])  # an ended item ignores its action, even a move
    assert obs[0].viewpoint == "a2" and obs[1].done and env.all_done
    assert env.paths == {"1_0": ["a0", "a1", "a2"], "2_0": ["b0", "b1", "b2", "b3"]}
    assert [st[0] for st in env.trajectories["2_0"]] == ["b0", "b1", "b2", "b3"]
    assert env.trajectories["2_0"][0][1] == pytest.approx(1.0)
    assert env.trajectories["1_0"][2] == ("a2", pytest.approx(math.pi / 2), 0.0)


def test_heading_override_and_cache(root):
    env = NavBatchEnv(root)
    env.reset([ep("1_0", "scanA", ["a0", "a5"])])
    (ob,) = env.step(["a1"], headings=[4.0])
    assert ob.heading == pytest.approx(4.0) and env.trajectories["1_0"][-1][1] == pytest.approx(4.0)
    assert env.neighbours("scanA", "a1") is env.neighbours("scanA", "a1")
    assert env.neighbours("scanA", "a1").viewpoints == ("a0", "a2", "a4")


def test_max_steps_ends_items(root):
    env = NavBatchEnv(root, max_steps=2)
    env.reset([ep("1_0", "scanA", ["a0", "a5"])])
    env.step(["a1"])
    (ob,) = env.step(["a2"])
    assert ob.done and ob.t == 2
    (ob,) = env.step(["a5"])
    assert ob.viewpoint == "a2" and env.paths["1_0"] == ["a0", "a1", "a2"]
    (ob,) = NavBatchEnv(root, max_steps=0).reset([ep("1_0", "scanA", ["a0", "a5"])])
    assert ob.done


def test_bad_actions(root):
    env = NavBatchEnv(root)
    env.reset([ep("1_0", "scanA", ["a0", "a5"])])
    with pytest.raises(InvalidAction, match=r"1_0.*'a5' is not a navigable neighbour of a0.*a1, a3"):
        env.step(["a5"])
    with pytest.raises(InvalidAction, match="not a navigable neighbour"):
        env.step(["a0"])  # staying is not a move
    with pytest.raises(InvalidAction, match="2 actions for a batch of 1"):
        env.step(["a1", "a1"])
    with pytest.raises(InvalidAction, match="appears twice"):
        env.reset([ep("1_0", "scanA", ["a0"]), ep("1_0", "scanA", ["a1"])])


# ---- teacher ----------------------------------------------------------------------------------
def test_gt_next_hop_on_and_off_path(root):
    g = root.graph("scanA")
    e = ep("4_0", "scanA", ["a0", "a3", "a4", "a5"])
    assert [gt_next_hop(g, e, v) for v in ["a0", "a3", "a4"]] == ["a3", "a4", "a5"]
    assert gt_next_hop(g, e, "a5") is None
    assert gt_next_hop(g, e, "a2") == "a5"  # off the path: shortest path to the goal
    assert gt_next_hop(g, e, "a1") in {"a2", "a4"}  # both 4 m from a5
    assert g.distance(gt_next_hop(g, e, "a1"), "a5") == pytest.approx(2.0)
    with pytest.raises(ValueError, match="no goal"):
        gt_next_hop(g, ep("6_0", "scanA", ["a0"], has_goal=False), "a0")


def test_gt_next_hop_loops_and_stays(root):
    g = root.graph("scanA")
    e = ep("9_0", "scanA", ["a0", "a1", "a4", "a1", "a2"])
    assert gt_next_hop(g, e, "a1") == "a2"  # no history: last occurrence
    assert gt_next_hop(g, e, "a1", visited=["a0", "a1"]) == "a4"
    assert gt_next_hop(g, e, "a1", visited=["a0", "a1", "a4", "a1"]) == "a2"
    assert gt_next_hop(g, ep("9_1", "scanA", ["a0", "a0", "a1"]), "a0") == "a1"


def _random_graph_root(tmp_path, rng, n):
    """A random connected graph (spanning tree + extra edges) in the connectivity format."""
    pos = rng.uniform(0, 10, size=(n, 3)) * [1, 1, 0.2]
    adj = np.zeros((n, n), bool)
    for i in range(1, n):
        j = int(rng.integers(0, i))
        adj[i, j] = adj[j, i] = True
    for _ in range(n):
        i, j = rng.integers(0, n, 2)
        if i != j:
            adj[i, j] = adj[j, i] = True
    ids = [f"v{k}" for k in rng.permutation(n)]
    conn = [
        {
            "image_id": ids[i],
            "pose": [1, 0, 0, pos[i, 0], 0, 1, 0, pos[i, 1], 0, 0, 1, pos[i, 2], 0, 0, 0, 1],
            "included": True,
            "unobstructed": adj[i].tolist(),
            "height": 1.5,
        }
        for i in range(n)
    ]
    f = tmp_path / "g_connectivity.json"
    f.write_text(json.dumps(conn))
    return load_scan_graph(f, "g"), ids, pos, adj


def _floyd(pos, adj):
    n = len(pos)
    d = np.where(adj, np.linalg.norm(pos[:, None] - pos[None], axis=-1), np.inf)
    np.fill_diagonal(d, 0)
    for k in range(n):
        d = np.minimum(d, d[:, k : k + 1] + d[k : k + 1, :])
    return d


def test_pid_target_matches_brute_force(tmp_path):
    rng = np.random.default_rng(0)
    checked = ties = 0
    for _trial in range(4):
        g, ids, pos, adj = _random_graph_root(tmp_path, rng, 6)
        d = _floyd(pos, adj)
        for cur, goal in itertools.product(range(6), range(6)):
            others = [k for k in range(6) if k != cur]
            for r in range(len(others) + 1):
                for subset in itertools.combinations(others, r):
                    cands = [ids[k] for k in subset]
                    if cur == goal:
                        assert pid_target(g, ids[cur], cands, ids[goal]) is None
                        continue
                    if not cands:
                        with pytest.raises(ValueError, match="no unvisited candidate"):
                            pid_target(g, ids[cur], cands, ids[goal])
                        continue
                    cost = {k: d[cur, k] + d[k, goal] for k in subset}
                    tied = [k for k in subset if cost[k] <= min(cost.values()) + 1e-6]
                    best = min(tied, key=lambda k: ids[k])
                    ties += len(tied) > 1
                    assert pid_target(g, ids[cur], cands, ids[goal]) == ids[best]
                    checked += 1
    assert checked > 1000 and ties > 100  # nodes along a shortest path tie: the id rule is exercised


def test_pid_ties_and_index_helpers(root):
    g = root.graph("scanA")
    # from a0 to a5 via a1 or a3 costs 6 m either way: the smaller id wins
    assert pid_target(g, "a0", ["a3", "a1"], "a5") == "a1"
    assert pid_target(g, "a0", ["a3", "a2"], "a5") == "a2"  # 4 + 2 == 2 + 4
    assert pid_target(g, "a1", ["a0", "a4"], "a5") == "a4"  # 2 + 2 < 2 + 6
    assert pid_target(g, "a5", ["a0"], "a5") is None
    cur, goal = g.idx("a1"), g.idx("a5")
    cand = [g.idx("a0"), g.idx("a4"), g.idx("a3")]
    assert pid_target_index(g.dist[cur], g.dist[:, goal], cand) == 1
    assert pid_target_index(g.dist[cur], g.dist[:, goal], []) == -1
    mask = np.zeros((2, g.num_nodes), bool)
    mask[0, cand] = True
    out = pid_target_masked(np.stack([g.dist[cur]] * 2), np.stack([g.dist[:, goal]] * 2), mask)
    assert out.tolist() == [g.idx("a4"), -1]
