"""Graph policy: graph map updates and partial-graph distances, GASA's distance bias, the batched
forward, the injection hook, panorama inputs and PID targets (against brute force)."""

from __future__ import annotations

import itertools
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from textdreamer.agents.rollout import IGNORE, _targets, panorama_inputs
from textdreamer.data.annotations import Episode
from textdreamer.data.connectivity import ScanGraph
from textdreamer.data.root import DatasetRoot
from textdreamer.env.graph_env import NavBatchEnv
from textdreamer.policy.graph_map import GraphMap, collate_graph_maps
from textdreamer.policy.model import GASA, DistanceBias, GraphPolicy, additive_mask
from textdreamer.policy_config import PolicyConfig


def cand(vp, d):
    return SimpleNamespace(viewpoint=vp, distance=d)


def neighbours(g: ScanGraph, vp: str):
    i = g.idx(vp)
    return [cand(g.viewpoints[j], float(np.linalg.norm(g.positions[j] - g.positions[i]))) for j in g.neighbors[i]]


@pytest.fixture
def root(tiny_root):
    return DatasetRoot(tiny_root)


# ---- graph map -----------------------------------------------------------------------------------
def test_graph_map_updates_by_hand(root):
    """scanA is a 2 m grid: a0 a1 a2 / a3 a4 a5 (a0-a3, a1-a4, a2-a5 vertical edges)."""
    g = root.graph("scanA")
    gm = GraphMap(g, "a0")
    gm.visit("a0", 0, neighbours(g, "a0"), mean_slot=0, cand_slots=[1, 2])  # a1, a3
    assert gm.nodes == ["a0", "a1", "a3"]
    assert gm.step_ids == [1, 0, 0] and gm.sources == [[0], [1], [2]]
    assert gm.distance("a1", "a3") == pytest.approx(4.0)  # only via a0: the a1..a3 diagonal is no edge
    gm.visit("a1", 1, neighbours(g, "a1"), mean_slot=3, cand_slots=[4, 5, 6])  # a0, a2, a4
    assert gm.unvisited_nodes() == ["a3", "a2", "a4"]
    assert gm.sources[gm.index["a1"]] == [3]  # a visited node = its panorama mean (rewritten)
    assert gm.sources[gm.index["a0"]] == [0]  # a visited candidate does not accumulate
    # a3 -> a4 is 2 m in the house but its edge has not been observed: 6 m over a0, a1
    assert gm.distance("a3", "a4") == pytest.approx(6.0)
    assert gm.hops[gm.index["a3"], gm.index["a4"]] == 3
    assert gm.path("a3", "a4") == ["a0", "a1", "a4"]
    gm.visit("a4", 2, neighbours(g, "a4"), mean_slot=7, cand_slots=[8, 9, 10])  # a1, a3, a5
    assert gm.distance("a3", "a4") == pytest.approx(2.0) and gm.path("a3", "a4") == ["a4"]
    assert gm.sources[gm.index["a3"]] == [2, 9]  # running mean of the two views that saw it
    assert gm.distance("a2", "a5") == pytest.approx(6.0)  # a2-a1-a4-a5
    assert gm.step_ids[gm.index["a4"]] == 3 and gm.visit_order == ["a0", "a1", "a4"]
    gm.record_stop("a0", 0.2), gm.record_stop("a1", 0.7), gm.record_stop("a4", 0.1)
    assert gm.best_stop_node() == "a1"

    pos = gm.position_features("a4", heading=0.0, elevation=0.0)
    # from a4 (2, 2) facing +y (heading 0): a5 at (4, 2) lies at heading +90 deg, 2 m, 1 hop
    k = gm.index["a5"]
    assert pos[k, :4] == pytest.approx([1.0, 0.0, 0.0, 1.0], abs=1e-6)
    assert pos[k, 4:] == pytest.approx([2 / 30, 2 / 30, 1 / 10])
    k = gm.index["a0"]  # a0 (0, 0): behind-left, heading 225 deg, euclid sqrt(8), path a4-a1-a0 = 4 m
    assert pos[k, :2] == pytest.approx([math.sin(math.radians(225)), math.cos(math.radians(225))], abs=1e-6)
    assert pos[k, 4:] == pytest.approx([math.sqrt(8) / 30, 4 / 30, 2 / 10])


def test_partial_graph_distances_match_scipy():
    """Random graphs, random visit orders: the incremental update equals Dijkstra on the observed edges."""
    rng = np.random.default_rng(3)
    for trial in range(20):
        n = int(rng.integers(5, 14))
        pos = np.c_[rng.uniform(0, 10, (n, 2)), np.zeros(n)]
        edges = {(i, i + 1) for i in range(n - 1)} | {tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(n)}
        nbrs = [sorted({b for a, b in edges if a == i} | {a for a, b in edges if b == i}) for i in range(n)]
        vps = [f"v{i}" for i in range(n)]
        g = ScanGraph(
            scan="s",
            viewpoints=vps,
            positions=pos,
            heights=np.zeros(n),
            neighbors=nbrs,
            dist=np.zeros((n, n)),
            hops=np.zeros((n, n)),
            pred=np.zeros((n, n), dtype=np.int32),
        )
        gm = GraphMap(g, "v0", capacity=2)  # tiny capacity: exercises growing
        observed, cur = set(), "v0"
        for t in range(int(rng.integers(1, n + 2))):
            cands = neighbours(g, cur)
            gm.visit(cur, t, cands, 0, range(len(cands)))
            observed |= {tuple(sorted((g.idx(cur), g.idx(c.viewpoint)))) for c in cands}
            cur = str(rng.choice(gm.unvisited_nodes() or gm.nodes))
            cur = gm.nodes[gm.index[cur]]
        ids = [g.idx(v) for v in gm.nodes]
        remap = {j: k for k, j in enumerate(ids)}
        rows = [remap[a] for a, b in observed] + [remap[b] for a, b in observed]
        cols = [remap[b] for a, b in observed] + [remap[a] for a, b in observed]
        w = [np.linalg.norm(pos[a] - pos[b]) for a, b in observed] * 2
        ref = shortest_path(csr_matrix((w, (rows, cols)), shape=(len(ids), len(ids))), directed=False)
        np.testing.assert_allclose(gm.dist, ref, atol=1e-9, err_msg=f"trial {trial}")
        for a, b in itertools.combinations(gm.nodes, 2):  # paths are real edges and have the right length
            p = [a] + gm.path(a, b)
            assert all(tuple(sorted((g.idx(x), g.idx(y)))) in observed for x, y in zip(p, p[1:]))
            length = sum(np.linalg.norm(pos[g.idx(x)] - pos[g.idx(y)]) for x, y in zip(p, p[1:]))
            assert length == pytest.approx(gm.distance(a, b)) and len(p) - 1 == gm.hops[gm.index[a], gm.index[b]]


def test_collate_pads_with_stop_first(root):
    g = root.graph("scanA")
    small, big = GraphMap(g, "a0"), GraphMap(g, "a1")
    small.visit("a0", 0, neighbours(g, "a0"), 0, [1, 2])
    big.visit("a1", 0, neighbours(g, "a1"), 3, [4, 5, 6])
    big.visit("a4", 1, neighbours(g, "a4"), 7, [8, 9, 10])
    gb = collate_graph_maps([small, big], ["a0", "a4"], [0.0, 1.0], [0.0, 0.0])
    n = len(big)
    assert gb.mask.shape == (2, 1 + n) and gb.pair_dists.shape == (2, 1 + n, 1 + n)
    assert gb.mask[0].tolist() == [True] * 4 + [False] * (n - 3)
    assert gb.vpids[0] == [None, "a0", "a1", "a3"]
    assert gb.visited[:, 0].tolist() == [False, False] and gb.step_ids[:, 0].tolist() == [0, 0]
    assert gb.action_mask[1].tolist() == [True] + [not v for v in (np.asarray(big.step_ids) > 0)]
    assert torch.all(gb.pair_dists[:, 0] == 0) and torch.all(gb.pos_feats[:, 0] == 0)
    assert gb.pair_dists[1, 1 + big.index["a0"], 1 + big.index["a5"]] == pytest.approx(6.0)
    # a3 is seen from a4 only: one source with weight 1; node_img gathers it from the bank
    k = big.index["a3"]
    assert gb.node_sources[1, k, 0] == 9 and gb.node_weights[1, k].tolist()[:1] == [1.0]
    bank = torch.randn(11, 5)
    img = GraphPolicy.gather_nodes(bank, gb)
    assert torch.allclose(img[1, big.index["a1"]], bank[3])
    assert torch.allclose(img[1, big.index["a4"]], bank[7])
    assert torch.allclose(img[1, big.index["a5"]], bank[10])


# ---- GASA ----------------------------------------------------------------------------------------
def test_gasa_adds_w_times_distance_plus_b():
    torch.manual_seed(0)
    b, s, h, heads = 2, 5, 8, 2
    gasa = GASA(h, heads)
    x = torch.randn(b, s, h)
    d = torch.rand(b, s, s) * 10
    d = (d + d.transpose(1, 2)) / 2
    mask = torch.ones(b, s, dtype=torch.bool)
    mask[1, -1] = False
    key_bias = additive_mask(mask)
    bias = DistanceBias(layers=1, heads=heads, shared=True)
    with torch.no_grad():
        bias.weight.fill_(-0.7)
        bias.bias.fill_(0.3)
    attn = gasa.attention(x, key_bias, bias(d))
    # by hand: softmax(q k^T / sqrt(d_h) + mask + w * D + b)
    q = gasa.attn.q(x).view(b, s, heads, h // heads).transpose(1, 2)
    k, _ = gasa.attn.project_kv(x)
    logits = q @ k.transpose(-1, -2) / math.sqrt(h // heads) + key_bias + (-0.7 * d + 0.3)[:, None]
    assert torch.allclose(attn, torch.softmax(logits, -1), atol=1e-6)
    plain = gasa.attention(x, key_bias, None)
    assert not torch.allclose(attn, plain)
    assert torch.all(attn[1, :, :, -1] == 0)  # padding gets no attention
    # b is constant per row: it cancels in the softmax; w*D does not
    with torch.no_grad():
        bias.weight.zero_()
    assert torch.allclose(gasa.attention(x, key_bias, bias(d)), plain, atol=1e-6)
    # a negative w moves attention mass to near nodes
    with torch.no_grad():
        bias.weight.fill_(-2.0)
    near = gasa.attention(x, key_bias, bias(d))
    expected_near = (near * d[:, None]).sum(-1).mean()
    assert expected_near < (plain * d[:, None]).sum(-1).mean()


def test_distance_bias_shared_or_per_head():
    d = torch.arange(9.0).view(1, 3, 3)
    shared = DistanceBias(layers=4, heads=3, shared=True)
    assert sum(p.numel() for p in shared.parameters()) == 2  # DUET: one scalar (w, b)
    assert shared(d, layer=2).shape == (1, 1, 3, 3)
    per = DistanceBias(layers=4, heads=3, shared=False)
    with torch.no_grad():
        per.weight.copy_(torch.arange(12.0).view(4, 3))
    out = per(d, layer=1)
    assert out.shape == (1, 3, 3, 3) and torch.equal(out[0, 2], 5.0 * d[0])


# ---- the model -----------------------------------------------------------------------------------
def tiny_cfg(**kw) -> PolicyConfig:
    base = dict(hidden_size=16, num_heads=2, pano_layers=1, graph_layers=2, ffn_mult=2, dropout=0.0)
    return PolicyConfig(**(base | kw))


def graph_batch(root, seed=0):
    g = root.graph("scanA")
    m1, m2 = GraphMap(g, "a0"), GraphMap(g, "a1")
    m1.visit("a0", 0, neighbours(g, "a0"), 0, [1, 2])
    m2.visit("a1", 0, neighbours(g, "a1"), 3, [4, 5, 6])
    m2.visit("a4", 1, neighbours(g, "a4"), 7, [8, 9, 10])
    return [m1, m2], ["a0", "a4"]


def test_forward_masks_and_batch_invariance(root):
    torch.manual_seed(0)
    model = GraphPolicy(tiny_cfg(), feat_dim=6, text_dim=10).eval()
    maps, cur = graph_batch(root)
    bank = torch.randn(11, 16)
    tok = torch.randn(2, 7, 10)
    tmask = torch.ones(2, 7, dtype=torch.bool)
    tmask[0, 4:] = False
    text = model.prepare_text(tok, tmask)
    gb = collate_graph_maps(maps, cur, [0.0, 0.5], [0.0, 0.0])
    out = model.navigate(text, model.gather_nodes(bank, gb), gb)
    assert out.logits.shape == gb.mask.shape and out.states.shape == (*gb.mask.shape, 16)
    assert torch.all(torch.isinf(out.logits[~gb.action_mask])) and torch.all(torch.isfinite(out.logits[gb.action_mask]))
    # each item alone (no padding, shorter text) gives the same logits
    for r in range(2):
        one = collate_graph_maps([maps[r]], [cur[r]], [[0.0, 0.5][r]], [0.0])
        length = int(tmask[r].sum())
        t1 = model.prepare_text(tok[r : r + 1, :length], tmask[r : r + 1, :length])
        o1 = model.navigate(t1, model.gather_nodes(bank, one), one)
        s = one.mask.shape[1]
        assert torch.allclose(o1.logits[0], out.logits[r, :s], atol=1e-5)


def test_gasa_flag_controls_distance_use(root):
    maps, cur = graph_batch(root)
    for gasa in (True, False):
        torch.manual_seed(0)
        model = GraphPolicy(tiny_cfg(gasa=gasa), 6, 10).eval()
        if gasa:
            with torch.no_grad():
                model.distance_bias.weight.fill_(-0.5)
        gb = collate_graph_maps(maps, cur, [0.0, 0.0], [0.0, 0.0])
        text = model.prepare_text(torch.randn(2, 5, 10), torch.ones(2, 5, dtype=torch.bool))
        img = model.gather_nodes(torch.randn(11, 16), gb)
        a = model.navigate(text, img, gb).logits
        gb.pair_dists = gb.pair_dists * 3
        b = model.navigate(text, img, gb).logits
        assert torch.allclose(a, b) is (not gasa)


class ScaleFusion(torch.nn.Module):
    """Test injection: adds a projection of the mean extra token to every graph token."""

    def __init__(self, h, hx):
        super().__init__()
        self.proj = torch.nn.Linear(hx, h)
        self.calls = []

    def forward(self, node_emb, extra_tokens, extra_mask):
        self.calls.append((tuple(node_emb.shape), tuple(extra_tokens.shape), tuple(extra_mask.shape)))
        m = extra_mask.unsqueeze(-1).float()
        return node_emb + self.proj((extra_tokens * m).sum(1) / m.sum(1)).unsqueeze(1)


def test_injection_hook(root):
    maps, cur = graph_batch(root)
    gb = collate_graph_maps(maps, cur, [0.0, 0.0], [0.0, 0.0])
    torch.manual_seed(0)
    plain = GraphPolicy(tiny_cfg(), 6, 10).eval()
    fusion = ScaleFusion(16, 12)
    fused = GraphPolicy(tiny_cfg(), 6, 10, injection=fusion).eval()
    missing = fused.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert sorted(missing) == ["injection.proj.bias", "injection.proj.weight"]
    assert any(n.startswith("injection.") for n, _ in fused.named_parameters())  # trained and checkpointed
    text_in = (torch.randn(2, 5, 10), torch.ones(2, 5, dtype=torch.bool))
    img = torch.randn(2, gb.mask.shape[1] - 1, 16)
    extra = torch.randn(2, 3, 12)
    base = plain.navigate(plain.prepare_text(*text_in), img, gb).logits
    # inactive without extra tokens: the same as the plain model (same weights)
    same = fused.navigate(fused.prepare_text(*text_in), img, gb).logits
    assert torch.allclose(base, same) and not fusion.calls
    out = fused.navigate(fused.prepare_text(*text_in), img, gb, extra_tokens=extra).logits
    assert fusion.calls == [((2, gb.mask.shape[1], 16), (2, 3, 12), (2, 3))]
    assert not torch.allclose(out[gb.action_mask], base[gb.action_mask])
    # the plain model ignores extra tokens
    assert torch.allclose(plain.navigate(plain.prepare_text(*text_in), img, gb, extra_tokens=extra).logits, base)


# ---- panorama inputs and teachers ----------------------------------------------------------------
def test_panorama_inputs_candidates_first(root):
    feats = {
        vp: np.arange(36 * 3, dtype=np.float32).reshape(36, 3) + i * 1000
        for i, vp in enumerate(root.graph("scanA").viewpoints)
    }
    env = NavBatchEnv(root, SimpleNamespace(get=lambda s, vp: feats[vp]), max_steps=None)
    eps = [Episode("1_0", "scanA", ["a1", "a2"], 0.0, "go", "1"), Episode("2_0", "scanA", ["a0", "a1"], 0.0, "go", "2")]
    obs = env.reset(eps)
    f, ang, types, mask, counts = panorama_inputs(obs)
    assert counts == [3, 2]
    ob = obs[0]
    assert f.shape[1] == 36 + sum(1 for _ in ob.candidates) - len({c.view_index for c in ob.candidates})
    for j, c in enumerate(ob.candidates):
        assert np.array_equal(f[0, j], feats["a1"][c.view_index]) and types[0, j] == 1
        assert ang[0, j] == pytest.approx(
            [math.sin(c.rel_heading), math.cos(c.rel_heading), math.sin(c.rel_elevation), math.cos(c.rel_elevation)],
            abs=1e-6,
        )
    assert types[0, 3:].sum() == 0 and mask[0].all() == (f.shape[1] == 36)
    used = {c.view_index for c in ob.candidates}
    rest = f[0, 3 : 3 + 36 - len(used)]
    assert sorted(int(r[0] - 1000) // 3 for r in rest) == [ix for ix in range(36) if ix not in used]


def brute_force_pid(g: ScanGraph, cur: str, unvisited: list[str], goal: str):
    if cur == goal:
        return {None}
    costs = {v: g.distance(cur, v) + g.distance(v, goal) for v in unvisited}
    best = min(costs.values())
    return {v for v, c in costs.items() if c <= best + 1e-6}


def test_pid_targets_against_brute_force(root):
    """Random partial maps on both scans: the rollout's PID target is a brute-force argmin."""
    rng = np.random.default_rng(0)
    checked = 0
    for trial in range(60):
        scan = ["scanA", "scanB"][trial % 2]
        g = root.graph(scan)
        start, goal = rng.choice(g.viewpoints, 2)
        gm, cur = GraphMap(g, str(start)), str(start)
        for t in range(int(rng.integers(1, 4))):
            gm.visit(cur, t, neighbours(g, cur), 0, range(len(neighbours(g, cur))))
            if not gm.unvisited_nodes():
                break
            cur = str(rng.choice(gm.unvisited_nodes()))
        if not gm.visited(cur):
            gm.visit(cur, 9, neighbours(g, cur), 0, range(len(neighbours(g, cur))))
        ep = Episode("1_0", scan, [str(start), str(goal)], 0.0, "go", "1")
        ob = SimpleNamespace(viewpoint=cur)
        vpids = [None] + gm.nodes
        (idx,), (vp,) = _targets("sample", root.graph, [ep], [ob], [gm], [vpids])
        unvisited = gm.unvisited_nodes()
        if cur != goal and not unvisited:
            assert idx == IGNORE
            continue
        assert vp in brute_force_pid(g, cur, unvisited, str(goal))
        assert idx == (0 if vp is None else 1 + gm.index[vp]) and (idx == 0 or not gm.visited(vp))
        checked += 1
    assert checked > 40


def test_teacher_targets_follow_ground_truth(root):
    g = root.graph("scanA")
    ep = Episode("1_0", "scanA", ["a0", "a1", "a2", "a5"], 0.0, "go", "1")
    gm = GraphMap(g, "a0")
    gm.visit("a0", 0, neighbours(g, "a0"), 0, [1, 2])
    (idx,), (vp,) = _targets("teacher", root.graph, [ep], [SimpleNamespace(viewpoint="a0")], [gm], [[None] + gm.nodes])
    assert vp == "a1" and idx == 1 + gm.index["a1"]
    gm.visit("a5", 1, neighbours(g, "a5"), 3, [4, 5])
    (idx,), (vp,) = _targets("teacher", root.graph, [ep], [SimpleNamespace(viewpoint="a5")], [gm], [[None] + gm.nodes])
    assert vp is None and idx == 0
