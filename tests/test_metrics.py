"""Reference metrics against an independent plain-Python implementation of the definitions.

The reference here reads the raw connectivity JSON itself (included + unobstructed edges, Euclidean
weights), runs its own heapq Dijkstra, and computes TL NE SR OSR SPL nDTW sDTW CLS with explicit loops,
so it shares no code with textdreamer.eval. Trajectories are deliberately not shortest paths: detours,
backtracking, early stops, overshoots, random walks and stops in place (repeated viewpoints).
"""

from __future__ import annotations

import heapq
import json
import math
import random

import pytest

from textdreamer.data.root import DatasetRoot
from textdreamer.eval import metrics
from textdreamer.eval.scorer import score

TH = 3.0


# ---- independent reference -------------------------------------------------------------------
class RefGraph:
    """Adjacency from the raw connectivity JSON and memoised single-source Dijkstra."""

    def __init__(self, conn_file):
        data = json.loads(open(conn_file).read())
        pos = {d["image_id"]: (d["pose"][3], d["pose"][7], d["pose"][11]) for d in data}
        self.adj = {d["image_id"]: {} for d in data if d["included"]}
        for d in data:
            if not d["included"]:
                continue
            for j, ok in enumerate(d["unobstructed"]):
                o = data[j]
                if ok and o["included"] and o["image_id"] != d["image_id"]:
                    w = math.dist(pos[d["image_id"]], pos[o["image_id"]])
                    self.adj[d["image_id"]][o["image_id"]] = w
                    self.adj[o["image_id"]][d["image_id"]] = w
        self._sp = {}

    def d(self, a, b):
        if a not in self._sp:
            best, heap = {a: 0.0}, [(0.0, a)]
            while heap:
                du, u = heapq.heappop(heap)
                if du > best[u]:
                    continue
                for v, w in self.adj[u].items():
                    if du + w < best.get(v, math.inf):
                        best[v] = du + w
                        heapq.heappush(heap, (du + w, v))
            self._sp[a] = best
        return self._sp[a].get(b, math.inf)


def ref_metrics(g: RefGraph, pred, ref, goal_set=None):
    p = [v for k, v in enumerate(pred) if k == 0 or v != pred[k - 1]]  # collapse stays
    length = lambda vs: sum(g.d(a, b) for a, b in zip(vs[:-1], vs[1:]))  # noqa: E731
    tl = length(p)
    goal = ref[-1]
    ne = g.d(p[-1], goal)
    if goal_set is None:
        sr = 1.0 if ne < TH else 0.0
        osr = 1.0 if min(g.d(v, goal) for v in p) < TH else 0.0
        best = g.d(ref[0], goal)
    else:
        sr = 1.0 if p[-1] in goal_set else 0.0
        osr = 1.0 if any(v in goal_set for v in p) else 0.0
        best = length(ref)
    spl = sr * best / max(tl, best)
    D = [[math.inf] * (len(ref) + 1) for _ in range(len(p) + 1)]
    D[0][0] = 0.0
    for i in range(1, len(p) + 1):
        for j in range(1, len(ref) + 1):
            D[i][j] = g.d(p[i - 1], ref[j - 1]) + min(D[i - 1][j], D[i][j - 1], D[i - 1][j - 1])
    ndtw = math.exp(-D[len(p)][len(ref)] / (TH * len(ref)))
    pc = sum(math.exp(-min(g.d(r, v) for v in p) / TH) for r in ref) / len(ref)
    epl = pc * length(ref)
    cls = pc * epl / (epl + abs(epl - length(p)))
    return {"TL": tl, "NE": ne, "SR": sr, "OSR": osr, "SPL": spl, "nDTW": ndtw, "sDTW": sr * ndtw, "CLS": cls}


def perturb(g: RefGraph, path, rng: random.Random):
    """A valid (edge or stay) trajectory from path[0] that is not the annotated/shortest path."""
    kind = rng.choice(["detour", "backtrack", "early", "overshoot", "stay", "walk", "mixed"])
    out = [path[0]]

    def wander(n):  # n random moves, sometimes stopping in place off the path
        for _ in range(n):
            out.append(rng.choice(sorted(g.adj[out[-1]])))
            if rng.random() < 0.25:
                out.append(out[-1])

    if kind == "walk":
        wander(rng.randint(1, 12))
        return out, kind
    for k, vp in enumerate(path[1:], 1):
        if kind in ("detour", "mixed") and rng.random() < 0.35:
            side = rng.choice(sorted(g.adj[out[-1]]))
            out += [side] * rng.randint(1, 2) + [out[-1]]
        if kind in ("backtrack", "mixed") and k >= 2 and rng.random() < 0.3:
            out += [path[k - 2], path[k - 1]]
        if kind in ("stay", "mixed") and rng.random() < 0.4:
            out += [out[-1]] * rng.randint(1, 2)
        out.append(vp)
        if kind == "early" and rng.random() < 0.4:
            break
    if kind in ("overshoot", "mixed"):
        wander(rng.randint(1, 4))
    return out, kind


def assert_close(lib: dict, exp: dict, what=""):
    for k in metrics.METRICS:
        assert lib[k] == pytest.approx(exp[k], abs=1e-4), f"{what} {k}: {lib[k]} != {exp[k]}"


# ---- hand-computed tiny cases ----------------------------------------------------------------
def _ix(g, vps):
    return [g.idx(v) for v in vps]


def test_hand_computed_detour(tiny_root):
    # scanA: a0 (0,0) a1 (2,0) a2 (4,0) / a3 (0,2) a4 (2,2) a5 (4,2), 2 m grid edges.
    g = DatasetRoot(tiny_root).graph("scanA")
    ref = ["a0", "a1", "a2"]
    pred = ["a0", "a3", "a0", "a1", "a2"]  # a 2-step detour to a3 and back: DTW = d(a3, a0) = 2
    m = metrics.episode_metrics(g, _ix(g, pred), _ix(g, ref))
    assert m["TL"] == pytest.approx(8.0) and m["NE"] == 0 and m["SR"] == 1 and m["OSR"] == 1
    assert m["SPL"] == pytest.approx(4.0 / 8.0)
    assert metrics.dtw(g, _ix(g, pred), _ix(g, ref)) == pytest.approx(2.0)
    assert m["nDTW"] == pytest.approx(math.exp(-2.0 / 9.0)) and m["sDTW"] == pytest.approx(math.exp(-2.0 / 9.0))
    assert m["CLS"] == pytest.approx(0.5)  # PC = 1, EPL = 4, LS = 4 / (4 + |4 - 8|)
    # stopping in place at a3 is collapsed: the same DTW, where the raw sequence would pay d(a3, a0) twice
    stay = metrics.episode_metrics(g, _ix(g, ["a0", "a3", "a3", "a0", "a1", "a2", "a2"]), _ix(g, ref))
    assert stay == pytest.approx(m)
    assert metrics.dtw(g, _ix(g, ["a0", "a3", "a3", "a0", "a1", "a2"]), _ix(g, ref)) == pytest.approx(4.0)


def test_hand_computed_early_stop(tiny_root):
    g = DatasetRoot(tiny_root).graph("scanA")
    m = metrics.episode_metrics(g, _ix(g, ["a0", "a1"]), _ix(g, ["a0", "a1", "a2"]))
    assert m["TL"] == pytest.approx(2.0) and m["NE"] == pytest.approx(2.0)
    assert m["SR"] == 1 and m["SPL"] == pytest.approx(1.0)  # 2 m from the goal is a success
    assert m["nDTW"] == pytest.approx(math.exp(-2.0 / 9.0))
    pc = (2 + math.exp(-2.0 / 3.0)) / 3
    assert m["CLS"] == pytest.approx(pc * (4 * pc) / (4 * pc + abs(4 * pc - 2)))
    far = metrics.episode_metrics(g, _ix(g, ["a0", "a3"]), _ix(g, ["a0", "a1", "a2", "a5"]))
    assert far["NE"] == pytest.approx(4.0) and far["SR"] == 0 and far["OSR"] == 0 and far["SPL"] == 0
    assert far["sDTW"] == 0


def test_summary_percent():
    rows = [{k: 1.0 for k in metrics.METRICS}, {k: 0.0 for k in metrics.METRICS}]
    s = metrics.summarize(rows)
    assert s["SR"] == pytest.approx(50.0) and s["TL"] == pytest.approx(0.5) and s["episodes"] == 2


def test_tiny_perturbed_against_reference(tiny_root):
    root = DatasetRoot(tiny_root)
    rng = random.Random(0)
    for ep in root.episodes("R2R", "val_unseen") + root.episodes("R2R", "train"):
        rg, g = RefGraph(root.graph_file(ep.scan)), root.graph(ep.scan)
        for _ in range(40):
            pred, kind = perturb(rg, ep.path, rng)
            assert_close(
                metrics.episode_metrics(g, _ix(g, pred), _ix(g, ep.path)), ref_metrics(rg, pred, ep.path), kind
            )


def test_tiny_reverie(tiny_root):
    """REVERIE: success = final viewpoint sees the object; SPL uses the annotated path length (6 m)."""
    bfile = tiny_root / "objects" / "REVERIE_BBoxes.json"
    boxes = json.loads(bfile.read_text())
    ep0 = DatasetRoot(tiny_root).episodes("REVERIE", "val_unseen")[0]
    boxes["scanA_a2"][ep0.obj_id] = boxes["scanA_a5"][ep0.obj_id]  # the object is also seen from a2
    bfile.write_text(json.dumps(boxes))
    root = DatasetRoot(tiny_root)
    preds = {ep0.instr_id: ["a0", "a1", "a2"]}
    s, per = score(root, "REVERIE", "val_unseen", preds)
    m = per[ep0.instr_id]
    assert m["SR"] == 1 and m["NE"] == pytest.approx(2.0) and m["SPL"] == pytest.approx(1.0)  # 6 / max(4, 6)
    m = score(root, "REVERIE", "val_unseen", {ep0.instr_id: ["a0", "a3", "a4"]})[1][ep0.instr_id]
    assert m["SR"] == 0 and m["OSR"] == 0 and m["NE"] == pytest.approx(2.0)  # R2R rules would call it a success
    m = score(root, "REVERIE", "val_unseen", {ep0.instr_id: ["a0", "a1", "a2", "a1", "a4", "a5", "a4"]})[1][
        ep0.instr_id
    ]
    assert m["SR"] == 0 and m["OSR"] == 1 and m["TL"] == pytest.approx(12.0)
    m = score(root, "REVERIE", "val_unseen", {ep0.instr_id: ["a0", "a1", "a4", "a3", "a4", "a5"]})[1][ep0.instr_id]
    assert m["SR"] == 1 and m["SPL"] == pytest.approx(6.0 / 10.0)


# ---- real data -------------------------------------------------------------------------------
def test_real_r2r_perturbed(real_root):
    """300 perturbed val_unseen trajectories through ``score`` against the independent reference."""
    root = DatasetRoot(real_root)
    rng = random.Random(1234)
    eps = rng.sample(root.episodes("R2R", "val_unseen"), 300)
    rgs = {s: RefGraph(root.graph_file(s)) for s in {ep.scan for ep in eps}}
    preds, kinds = {}, {}
    for ep in eps:
        preds[ep.instr_id], kinds[ep.instr_id] = perturb(rgs[ep.scan], ep.path, rng)
    summary, per = score(root, "R2R", "val_unseen", preds, allow_partial=True)
    assert summary["episodes"] == 300
    successes = 0
    for ep in eps:
        exp = ref_metrics(rgs[ep.scan], preds[ep.instr_id], ep.path)
        assert_close(per[ep.instr_id], exp, f"{ep.instr_id} ({kinds[ep.instr_id]})")
        successes += exp["SR"]
    assert summary["SR"] == pytest.approx(100 * successes / 300)
    assert 0 < successes < 300  # the perturbations really mix successes and failures


def test_real_reverie_perturbed(real_root):
    root = DatasetRoot(real_root)
    boxes = json.loads((real_root / "objects" / "REVERIE_BBoxes.json").read_text())
    rng = random.Random(7)
    eps = rng.sample(root.episodes("REVERIE", "val_unseen"), 60)
    rgs = {s: RefGraph(root.graph_file(s)) for s in {ep.scan for ep in eps}}
    preds = {ep.instr_id: perturb(rgs[ep.scan], ep.path, rng)[0] for ep in eps}
    _, per = score(root, "REVERIE", "val_unseen", preds, allow_partial=True)
    for ep in eps:
        goal_set = {vp for vp in rgs[ep.scan].adj if ep.obj_id in boxes.get(f"{ep.scan}_{vp}", {})}
        assert_close(per[ep.instr_id], ref_metrics(rgs[ep.scan], preds[ep.instr_id], ep.path, goal_set), ep.instr_id)
