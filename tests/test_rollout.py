"""Batched graph-policy rollouts: teacher forcing walks the ground truth, multi-hop moves follow
graph edges while the other items wait, the decision horizon ends on STOP, stop_at_best, argmax
does not stop at the goal (training modes do), per-mode losses of twin batches, determinism, and
the sharing of one forward between items with the same history."""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
import pytest
import torch

from test_policy_train import add_features
from textdreamer.agents.rollout import TEXT_ID, rollout, twin_episodes
from textdreamer.config import load_config
from textdreamer.data.root import DatasetRoot
from textdreamer.env.graph_env import NavBatchEnv
from textdreamer.policy.instruction import InstructionCache
from textdreamer.policy.model import GraphPolicy
from textdreamer.train.policy_trainer import open_features
from tinyroot import make_tiny_root

TEXT_DIM = 12


class HashEncoder:
    """A deterministic stand-in for MiniLM: one token per word, its vector seeded by the word's CRC."""

    dim = TEXT_DIM

    def encode(self, texts):
        words = [t.lower().split() for t in texts]
        length = max(len(w) for w in words)
        tok = torch.zeros(len(texts), length, self.dim)
        mask = torch.zeros(len(texts), length, dtype=torch.bool)
        for k, ws in enumerate(words):
            for j, w in enumerate(ws):
                rng = np.random.default_rng(zlib.crc32(w.encode()))
                tok[k, j] = torch.from_numpy(rng.standard_normal(self.dim).astype(np.float32))
                mask[k, j] = True
        return tok, mask


class StopShift(torch.nn.Module):
    """Wraps the action head and adds ``shift`` to the STOP logit (column 0)."""

    def __init__(self, head, shift: float):
        super().__init__()
        self.inner, self.shift = head, shift

    def forward(self, x, allowed):
        out = self.inner(x, allowed)
        return torch.cat([out[:, :1] + self.shift, out[:, 1:]], 1)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(root, features, episodes with goals) on one tiny root with random view features."""
    path = make_tiny_root(tmp_path_factory.mktemp("rollout") / "root")
    add_features(path)
    root = DatasetRoot(path)
    eps = [ep for split in ("train", "val_seen", "val_unseen") for ep in root.episodes("R2R", split)]
    assert len(eps) == 7 and all(ep.has_goal for ep in eps)
    return root, open_features(root, None), eps


@pytest.fixture
def root(world):
    return world[0]


@pytest.fixture
def env(world):
    return NavBatchEnv(world[0], world[1], max_steps=None)


@pytest.fixture
def eps(world):
    return world[2]


@pytest.fixture
def texts():
    return InstructionCache(HashEncoder())


def make_model(world, seed: int = 0, stop_shift: float | None = None) -> GraphPolicy:
    pc = dataclasses.replace(load_config("tiny").policy, dropout=0.0, feat_dropout=0.0)
    torch.manual_seed(seed)
    model = GraphPolicy(pc, world[1].dim, TEXT_DIM)
    if stop_shift is not None:
        model.head = StopShift(model.head, stop_shift)
    return model.eval()


def vps(traj) -> list[str]:
    return [s[0] for s in traj]


# ---- teacher forcing ---------------------------------------------------------------------------------
def test_teacher_walks_the_ground_truth_path(world, env, eps, texts):
    model = make_model(world)
    res = rollout(model, env, eps, texts, "teacher", max_steps=15)
    for ep in eps:
        assert vps(res.trajectories[ep.instr_id]) == ep.path, ep.instr_id
        assert res.graph_maps[ep.instr_id].visit_order == ep.path  # one decision per path node, STOP at the goal
    assert res.decisions == sum(len(ep.path) for ep in eps)
    assert res.targets == {"teacher": res.decisions}  # every decision is supervised
    assert float(res.loss.detach()) > 0 and torch.allclose(res.losses["teacher"], res.loss)
    assert env.all_done


# ---- multi-hop moves ---------------------------------------------------------------------------------
def test_sampled_multi_hop_moves_follow_edges_and_others_wait(world, env, eps, texts, root):
    model = make_model(world, seed=1)
    batch = [e for s in ("#a", "#b", "#c") for e in twin_episodes(eps, s)]
    torch.manual_seed(0)
    res = rollout(model, env, batch, texts, "sample", max_steps=12)
    multi = 0
    for ep in batch:
        path = vps(res.trajectories[ep.instr_id])
        order = res.graph_maps[ep.instr_id].visit_order
        g = root.graph(ep.scan)
        assert path[0] == ep.start
        assert all(a == b or g.is_edge(a, b) for a, b in zip(path, path[1:])), (ep.instr_id, path)
        # the decision nodes are passed in order and the item ends where it made its last decision
        # (an item that did not wait while another walked its hops would be stopped elsewhere)
        it = iter(path)
        assert all(v in it for v in order), (order, path)
        assert path[-1] == order[-1], (ep.instr_id, order, path)
        multi += len(path) > len(order)  # more moves than decisions - 1: a move of several hops
    assert multi > 0, "no multi-hop move happened: the test did not exercise it"
    assert env.all_done
    assert res.decisions == sum(len(gm.visit_order) for gm in res.graph_maps.values())


# ---- the decision horizon ----------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["sample", "argmax"])
def test_last_decision_at_max_steps_is_stop(world, env, eps, texts, mode):
    model = make_model(world, stop_shift=-1e9)  # the policy itself never stops
    torch.manual_seed(0)
    res = rollout(model, env, eps, texts, mode, max_steps=2)
    for ep in eps:
        order = res.graph_maps[ep.instr_id].visit_order
        assert len(order) == 2, (ep.instr_id, order)  # no start is a goal: both decisions are made
        assert vps(res.trajectories[ep.instr_id])[-1] == order[-1]  # the second decision did not move
    assert res.decisions == 2 * len(eps)
    assert env.all_done  # every episode was ended (STOP sent to the env)
    # an untrained policy (that may stop on its own) never exceeds the horizon either
    torch.manual_seed(0)
    res = rollout(make_model(world), env, eps, texts, mode, max_steps=2)
    assert all(len(gm.visit_order) <= 2 for gm in res.graph_maps.values()) and env.all_done


# ---- stop_at_best ------------------------------------------------------------------------------------
def test_stop_at_best_ends_at_the_highest_stop_probability(world, env, eps, texts):
    model = make_model(world, seed=2, stop_shift=-5.0)  # STOP never wins the argmax, yet its probability varies
    # 3 decisions leave unvisited nodes in both houses (an exhausted map records P(STOP) = 1 at its last node)
    best = rollout(model, env, eps, texts, "argmax", max_steps=3, stop_at_best=True)
    moved = 0
    for ep in eps:
        gm = best.graph_maps[ep.instr_id]
        assert len(gm.stop_probs) == len(gm.visit_order) == 3 and gm.unvisited_nodes()
        assert 0 < min(gm.stop_probs.values()) and max(gm.stop_probs.values()) < 0.05  # P(STOP), shifted by -5
        assert vps(best.trajectories[ep.instr_id])[-1] == gm.best_stop_node()
        assert gm.best_stop_node() == max(gm.stop_probs, key=gm.stop_probs.get)
        moved += gm.best_stop_node() != gm.visit_order[-1]
    assert moved > 0, "every best node was the last one: stop_at_best was not exercised"
    last = rollout(model, env, eps, texts, "argmax", max_steps=3, stop_at_best=False)
    for ep in eps:
        gm = last.graph_maps[ep.instr_id]
        assert gm.visit_order == best.graph_maps[ep.instr_id].visit_order  # same greedy decisions
        assert vps(last.trajectories[ep.instr_id])[-1] == gm.visit_order[-1]


# ---- stopping at the goal ----------------------------------------------------------------------------
def test_argmax_moves_on_at_the_goal_training_modes_stop_there(world, env, eps, texts, root):
    model = make_model(world, stop_shift=-1e9)
    res = rollout(model, env, eps, texts, "argmax", max_steps=10)
    passed = 0
    for ep in eps:
        order = res.graph_maps[ep.instr_id].visit_order
        nodes = root.graph(ep.scan).viewpoints
        # never STOP: it explores every node of the house once, whether it stood on its goal or not
        assert sorted(order) == sorted(nodes), (ep.instr_id, order)
        probs = res.graph_maps[ep.instr_id].stop_probs  # P(STOP) is 0 until the map is exhausted
        assert probs == {v: 1.0 if v == order[-1] else 0.0 for v in order}
        passed += ep.goal in order[:-1]
    assert passed > 0, "no item stood on its goal before its last decision"

    torch.manual_seed(0)
    res = rollout(model, env, eps, texts, "sample", max_steps=10)
    for ep in eps:
        order = res.graph_maps[ep.instr_id].visit_order
        assert order[-1] == ep.goal and ep.goal not in order[:-1], (ep.instr_id, order)
        assert vps(res.trajectories[ep.instr_id])[-1] == ep.goal
    res = rollout(model, env, eps, texts, "teacher", max_steps=10)
    for ep in eps:
        assert vps(res.trajectories[ep.instr_id]) == ep.path


# ---- twins and per-mode losses -----------------------------------------------------------------------
def test_twin_batch_losses_per_mode(world, env, eps, texts):
    model = make_model(world).train()
    b = len(eps)
    both = twin_episodes(eps, "#bc") + twin_episodes(eps, "#pid")
    assert [e.instr_id for e in both] == [e.instr_id + s for s in ("#bc", "#pid") for e in eps]
    assert all(t.extra[TEXT_ID] == e.instr_id for t, e in zip(both, eps + eps))
    assert all(TEXT_ID not in e.extra for e in eps)  # the originals are untouched
    torch.manual_seed(0)
    res = rollout(model, env, both, texts, ["teacher"] * b + ["sample"] * b, max_steps=8)
    assert set(res.losses) == set(res.targets) == {"teacher", "sample"}
    assert torch.allclose(res.losses["teacher"] + res.losses["sample"], res.loss)
    assert float(res.losses["teacher"].detach()) > 0 and float(res.losses["sample"].detach()) > 0
    assert set(res.trajectories) == {e.instr_id for e in both}
    dec = {s: sum(len(res.graph_maps[e.instr_id + s].visit_order) for e in eps) for s in ("#bc", "#pid")}
    assert res.decisions == dec["#bc"] + dec["#pid"]
    assert res.targets["teacher"] == dec["#bc"] == sum(len(e.path) for e in eps)
    assert 0 < res.targets["sample"] <= dec["#pid"]
    # the instruction cache holds the originals only (the twins share their tokens): asking for them encodes nothing
    assert len(texts) == b
    encoded = texts.encoded
    texts.batch([e.instr_id for e in eps], [e.instruction for e in eps])
    assert texts.encoded == encoded and len(texts) == b
    res.loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    for prefix in ("text_proj.", "panorama.", "layers.", "head."):
        assert any(float(g.abs().sum()) > 0 for n, g in grads.items() if n.startswith(prefix)), prefix


# ---- determinism -------------------------------------------------------------------------------------
def test_sampling_is_deterministic_under_a_seed(world, env, eps, texts):
    model = make_model(world, seed=3)

    def run(seed):
        torch.manual_seed(seed)
        res = rollout(model, env, eps, texts, "sample", max_steps=8)
        return res.trajectories, res.loss

    t1, l1 = run(5)
    t2, l2 = run(5)
    assert t1 == t2 and torch.equal(l1, l2)
    others = [run(s)[0] for s in range(4)]
    assert any(t != t1 for t in others), "the trajectories do not depend on the seed: nothing was sampled"


# ---- shared forwards for identical histories ---------------------------------------------------------
def count_rows(model, method: str = "encode_panorama") -> list[int]:
    """Record the batch size of every call of ``model.<method>`` (panorama: one row per pose first met;
    navigate: one row per distinct history)."""
    rows, inner = [], getattr(model, method)

    def wrapped(first, *a):
        rows.append(first.tokens.shape[0] if method == "navigate" else first.shape[0])
        return inner(first, *a)

    setattr(model, method, wrapped)
    return rows


def test_identical_histories_share_one_forward(world, env, eps, texts):
    sub = eps[:3]  # 1_0 and 1_1: same path and start pose, different instructions; 2_0
    assert sub[0].path == sub[1].path and sub[0].instruction != sub[1].instruction
    model = make_model(world, seed=4)
    rows, nav_rows = count_rows(model), count_rows(model, "navigate")
    twins = twin_episodes(sub, "#x") + twin_episodes(sub, "#y")
    res = rollout(model, env, twins, texts, "argmax", max_steps=6)
    assert nav_rows[0] == 3 and max(nav_rows) <= 3  # each twin pair runs one forward; instructions do not merge
    assert rows[0] == 2  # 1_0 and 1_1 start at the same pose: one panorama forward for both
    for e in sub:
        x, y = res.graph_maps[e.instr_id + "#x"], res.graph_maps[e.instr_id + "#y"]
        assert res.trajectories[e.instr_id + "#x"] == res.trajectories[e.instr_id + "#y"]
        assert x.visit_order == y.visit_order and x.stop_probs == y.stop_probs
    p0 = res.graph_maps["1_0#x"].stop_probs[sub[0].start]
    assert p0 != res.graph_maps["1_1#x"].stop_probs[sub[0].start]  # not merged: the instruction matters
    # the same items alone (no twin) decide the same
    alone = rollout(model, env, sub, texts, "argmax", max_steps=6)
    for e in sub:
        assert vps(alone.trajectories[e.instr_id]) == vps(res.trajectories[e.instr_id + "#x"])

    # a teacher twin that shares its forwards with a sampled twin gets the loss and gradients of a
    # teacher rollout alone
    model.train()
    rows.clear(), nav_rows.clear()
    b = len(sub)
    both = twin_episodes(sub, "#bc") + twin_episodes(sub, "#pid")
    torch.manual_seed(0)
    mixed = rollout(model, env, both, texts, ["teacher"] * b + ["sample"] * b, max_steps=6)
    assert nav_rows[0] == 3 and rows[0] == 2  # the twins start with one shared forward
    model.zero_grad()
    mixed.losses["teacher"].backward()
    g_mixed = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    teacher = rollout(model, env, twin_episodes(sub, "#bc"), texts, "teacher", max_steps=6)
    assert torch.allclose(mixed.losses["teacher"], teacher.loss, rtol=1e-5)
    assert mixed.targets["teacher"] == teacher.targets["teacher"]
    for e in sub:
        assert mixed.trajectories[e.instr_id + "#bc"] == teacher.trajectories[e.instr_id + "#bc"]
    model.zero_grad()
    teacher.loss.backward()
    for n, p in model.named_parameters():
        if p.grad is not None:
            assert torch.allclose(g_mixed[n], p.grad, rtol=1e-4, atol=1e-7), n


def test_each_pose_is_encoded_once_per_rollout(world, env, eps, texts, monkeypatch):
    """Sampled twins revisit poses (their own and each other's): every pose gets one panorama forward,
    and the decisions equal those of the items run one at a time (no sharing possible)."""
    import textdreamer.agents.rollout as rollout_module

    encoded = []
    inner = rollout_module.panorama_inputs

    def recording(observations):
        encoded.extend((o.scan, o.viewpoint, round(o.heading, 9)) for o in observations)
        return inner(observations)

    monkeypatch.setattr(rollout_module, "panorama_inputs", recording)
    model = make_model(world, seed=2)
    sub = eps[:4]
    items = [e for s in range(3) for e in twin_episodes(sub, f"#{s}")]
    torch.manual_seed(3)
    res = rollout(model, env, items, texts, "argmax", max_steps=8)
    assert len(encoded) == len(set(encoded))
    assert len(encoded) < res.decisions  # poses were shared
    for e in sub:
        alone = rollout(model, env, [e], texts, "argmax", max_steps=8)
        assert vps(alone.trajectories[e.instr_id]) == vps(res.trajectories[e.instr_id + "#0"])
        assert alone.graph_maps[e.instr_id].stop_probs == pytest.approx(res.graph_maps[e.instr_id + "#0"].stop_probs)
    encoded.clear()
    torch.manual_seed(3)
    sampled = rollout(model, env, items, texts, "sample", max_steps=8)  # the copies part ways and meet again
    assert len(encoded) == len(set(encoded)) and len(encoded) < sampled.decisions
