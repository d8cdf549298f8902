"""Batched episodes of the graph policy on a :class:`~textdreamer.env.graph_env.NavBatchEnv`.

One function, :func:`rollout`, serves training and evaluation (DUET ``GMapNavAgent.rollout``):

* ``mode="teacher"`` (behaviour cloning): the agent follows the ground truth (``gt_next_hop``);
  the loss is the cross-entropy of the policy on the ground-truth action.
* ``mode="sample"`` (PID): the agent samples from the policy; the target is the pseudo
  demonstrator's action (``pid_target`` over the unvisited nodes of its partial graph).
* ``mode="argmax"``: greedy decoding, no targets (test splits work).

In training modes an episode ends when the agent stands on the goal (DUET), on STOP, when no
unvisited node is left, or at the last decision (``max_steps``: the last decision is always STOP).
A chosen node that is not adjacent is reached along the partial-graph shortest path; every hop is
an env step, so ``env.trajectories`` holds the full trajectory. With ``stop_at_best`` the agent ends
at the visited node with the highest recorded STOP probability (DUET, also at evaluation).

Multi-hop moves step the env hop by hop with ``wait`` flags for the items that have arrived. The
env is used without a move limit (``max_steps=None``): the decision horizon is ``max_steps`` here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from ..data.annotations import Episode
from ..data.connectivity import NUM_VIEWS, angle_features
from ..env.teacher import gt_next_hop, pid_target
from ..policy.graph_map import GraphMap, collate_graph_maps
from ..policy.instruction import InstructionCache
from ..policy.model import GraphPolicy

MODES = ("teacher", "sample", "argmax")
IGNORE = -100  # cross-entropy ignore index (no target at this step)
TEXT_ID = "_text_id"  # Episode.extra key: the instr_id whose cached instruction tokens a twin uses

# extra per-step tokens for the policy's injection hook: f(active observations) -> (tokens [B, M, H_x], mask [B, M])
StepTokens = Callable[[list], tuple[torch.Tensor, torch.Tensor]]


@dataclass
class RolloutResult:
    """What one batched rollout produced.

    Attributes:
        loss: scalar tensor, the summed cross-entropy over all supervised decisions (0 in argmax mode).
        losses: ``{mode: summed cross-entropy of that mode's items}``.
        targets: ``{mode: number of supervised decisions}`` (ignored ones excluded).
        decisions: number of policy decisions made.
        trajectories: ``{instr_id: [(vp, heading, elevation), ...]}`` (every hop, as the env recorded it).
        graph_maps: ``{instr_id: GraphMap}`` at the end (for inspection and plots).
    """

    loss: torch.Tensor
    losses: dict[str, torch.Tensor] = field(default_factory=dict)
    targets: dict[str, int] = field(default_factory=dict)
    decisions: int = 0
    trajectories: dict[str, list[tuple[str, float, float]]] = field(default_factory=dict)
    graph_maps: dict[str, GraphMap] = field(default_factory=dict)


def panorama_inputs(observations) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Panorama tokens as DUET orders them: one token per candidate (its view's feature and the angle
    of the exact neighbour direction, nav type 1), then the views no candidate uses (nav type 0).

    Returns feats [B, P, D], angles [B, P, 4], nav_types [B, P] int64, mask [B, P] bool (P = the longest
    panorama), and the candidate count of each item.
    """
    rows, counts = [], []
    for ob in observations:
        cands = ob.candidates
        used = {c.view_index for c in cands}
        rest = [ix for ix in range(NUM_VIEWS) if ix not in used]
        view_ix = [c.view_index for c in cands] + rest
        cand_ang = angle_features([c.rel_heading for c in cands], [c.rel_elevation for c in cands]).reshape(-1, 4)
        ang = np.concatenate([cand_ang, ob.angle_feats[rest]], 0)
        rows.append((ob.view_feats[view_ix], ang, len(cands)))
        counts.append(len(cands))
    p = max(r[0].shape[0] for r in rows)
    d = rows[0][0].shape[1]
    feats = np.zeros((len(rows), p, d), dtype=np.float32)
    angles = np.zeros((len(rows), p, 4), dtype=np.float32)
    types = np.zeros((len(rows), p), dtype=np.int64)
    mask = np.zeros((len(rows), p), dtype=bool)
    for k, (f, a, c) in enumerate(rows):
        feats[k, : len(f)] = f
        angles[k, : len(f)] = a
        types[k, :c] = 1
        mask[k, : len(f)] = True
    return feats, angles, types, mask, counts


def _targets(
    mode: str, graphs, episodes: list[Episode], obs, gmaps: list[GraphMap], vpids
) -> tuple[list[int], list[str | None]]:
    """Per active item: target index in ``vpids`` (IGNORE when none) and the teacher's viewpoint."""
    idx, vps = [], []
    for ep, ob, gm, _ids in zip(episodes, obs, gmaps, vpids):
        g = graphs(ep.scan)
        if mode == "teacher":
            vp = gt_next_hop(g, ep, ob.viewpoint, visited=gm.visit_order)
        else:
            unvisited = gm.unvisited_nodes()
            if ob.viewpoint == ep.goal:
                vp = None
            elif not unvisited:
                idx.append(IGNORE), vps.append(None)
                continue
            else:
                try:
                    vp = pid_target(g, ob.viewpoint, unvisited, ep.goal)
                except ValueError:  # no candidate reaches the goal: DUET ignores the item
                    idx.append(IGNORE), vps.append(None)
                    continue
        if vp is None:
            idx.append(0)
        else:
            k = gm.index.get(vp)
            idx.append(k + 1 if k is not None and not gm.visited(vp) else IGNORE)
        vps.append(vp)
    return idx, vps


def _execute(env, plans: dict[int, list[str]], stops: set[int]) -> None:
    """Walk each planned item along its hops (the others wait), then STOP the items in ``stops``."""
    b = env.batch_size
    rounds = max((len(p) for p in plans.values()), default=0)
    for r in range(rounds):
        acts = [plans[k][r] if k in plans and r < len(plans[k]) else None for k in range(b)]
        env.step(acts, wait=[k not in plans or r >= len(plans[k]) for k in range(b)])
    if stops:
        env.step([None] * b, wait=[k not in stops for k in range(b)])


def rollout(
    model: GraphPolicy,
    env,
    episodes: list[Episode],
    texts: InstructionCache,
    mode: str | list[str],
    max_steps: int,
    stop_at_best: bool = False,
    step_tokens: StepTokens | None = None,
    device: str | torch.device = "cpu",
) -> RolloutResult:
    """Run ``episodes`` as one batch; see the module docstring for the modes.

    ``mode`` is one mode for the batch or one per episode: the trainer runs the teacher-forced and
    the sampled copy of each episode in one batch (``episodes`` then holds each episode twice; the
    env needs distinct instr_ids, see :func:`twin_episodes`). ``loss`` is the sum over all items;
    ``losses[m]`` the sum over the items of mode m. Gradients flow through every step's panorama and
    graph forward unless the caller runs it under ``torch.no_grad()``. Sampling uses torch's global
    RNG (seeded by the trainer).
    """
    b = len(episodes)
    modes = [mode] * b if isinstance(mode, str) else list(mode)
    if len(modes) != b or any(m not in MODES for m in modes):
        raise ValueError(f"mode must be one of {MODES} or one of them per episode, got {mode!r}")
    train = [m != "argmax" for m in modes]
    graphs = env.root.graph
    obs = env.reset(episodes)
    text_ids = [ep.extra.get(TEXT_ID, ep.instr_id) for ep in episodes]
    instruction = {tid: ep.instruction for tid, ep in zip(text_ids, episodes)}  # one row per text (twins share it)
    text_row = {tid: r for r, tid in enumerate(instruction)}
    tok, tmask = texts.batch(list(instruction), list(instruction.values()))
    text = model.prepare_text(tok.to(device), tmask.to(device))
    gmaps = [GraphMap(graphs(ep.scan), ep.start) for ep in episodes]
    histories = _Histories()
    hist = [histories.start(text_ids[k], obs[k]) for k in range(b)]
    ended = [ob.done for ob in obs]
    bank: list[torch.Tensor] = []  # per step, the [mean, candidate] tokens of the poses first met then
    n_slots = 0
    pose_slots: dict[tuple, tuple[int, int]] = {}
    item_loss = torch.zeros(b, device=device)  # summed CE per item
    result = RolloutResult(loss=item_loss.sum())
    result.targets = {m: 0 for m in set(modes)}
    for t in range(max_steps):
        active = [k for k in range(b) if not ended[k]]
        if not active:
            break
        # items with the same history (instruction and decision poses) get the same model inputs:
        # the forward runs once per distinct history (``uniq``) and ``inv`` maps each active item to it
        first: dict[int, int] = {}
        inv, uniq = [], []
        for k in active:
            u = first.setdefault(hist[k], len(uniq))
            if u == len(uniq):
                uniq.append(k)
            inv.append(u)
        a_obs = [obs[k] for k in active]
        u_obs = [obs[k] for k in uniq]
        rows = torch.as_tensor(active, device=device)
        # the panorama tokens depend on the pose alone: a pose met before in this rollout (by another
        # history, an earlier step or a revisit) reuses its bank slots, so each pose is encoded once
        poses = {k: _Histories.pose(obs[k]) for k in active}
        fresh_at = {poses[k]: obs[k] for k in uniq if poses[k] not in pose_slots}
        fresh = list(fresh_at.values())
        if fresh:
            feats, angles, types, pmask, ncand = panorama_inputs(fresh)
            pmask_t = torch.from_numpy(pmask).to(device)
            pano = model.encode_panorama(
                torch.from_numpy(feats).to(device),
                torch.from_numpy(angles).to(device),
                torch.from_numpy(types).to(device),
                pmask_t,
            )  # [F, P, H]
            mean = (pano * pmask_t.unsqueeze(-1)).sum(1) / pmask_t.sum(1, keepdim=True)  # [F, H]
            width = 1 + max(ncand)
            bank.append(torch.cat([mean.unsqueeze(1), pano[:, : width - 1]], 1).reshape(-1, pano.shape[-1]))
            for j, pose in enumerate(fresh_at):  # pose -> (offset of its [mean, candidates] block, candidate count)
                pose_slots[pose] = (n_slots + j * width, ncand[j])
            n_slots += len(fresh) * width
        for k in active:
            off, n_cand = pose_slots[poses[k]]
            gmaps[k].visit(obs[k].viewpoint, t, obs[k].candidates, off, range(off + 1, off + 1 + n_cand))
        a_maps = [gmaps[k] for k in active]
        gb = collate_graph_maps(
            [gmaps[k] for k in uniq],
            [o.viewpoint for o in u_obs],
            [o.heading for o in u_obs],
            [o.elevation for o in u_obs],
        ).to(device)
        node_img = model.gather_nodes(torch.cat(bank), gb)
        extra, extra_mask = step_tokens(u_obs) if step_tokens is not None else (None, None)
        if extra is not None:
            extra = extra.to(device)
        u_text_rows = torch.as_tensor([text_row[text_ids[k]] for k in uniq], device=device)
        out = model.navigate(text.select(u_text_rows), node_img, gb, extra, extra_mask)
        logits = out.logits if len(uniq) == len(active) else out.logits[torch.as_tensor(inv, device=device)]
        vpids = [gb.vpids[u] for u in inv]
        probs = torch.softmax(logits.detach(), -1)
        for gm, o, p in zip(a_maps, a_obs, probs[:, 0].tolist()):
            gm.record_stop(o.viewpoint, p)
        result.decisions += len(active)

        a_eps = [episodes[k] for k in active]
        a_modes = [modes[k] for k in active]
        tgt, tgt_vps = [IGNORE] * len(active), [None] * len(active)
        for m in ("teacher", "sample"):
            sel = [r for r, am in enumerate(a_modes) if am == m]
            if sel:
                ti, tv = _targets(
                    m,
                    graphs,
                    [a_eps[r] for r in sel],
                    [a_obs[r] for r in sel],
                    [a_maps[r] for r in sel],
                    [vpids[r] for r in sel],
                )
                for r, i, v in zip(sel, ti, tv):
                    tgt[r], tgt_vps[r] = i, v
                result.targets[m] += sum(1 for i in ti if i != IGNORE)
        if any(train[k] for k in active):
            ce = F.cross_entropy(
                logits, torch.as_tensor(tgt, device=device), ignore_index=IGNORE, reduction="none"
            )  # [Ba], 0 where ignored
            item_loss = item_loss.index_add(0, rows, ce)
        choice = [0] * len(active)
        sample_rows = [r for r, am in enumerate(a_modes) if am == "sample"]
        if sample_rows:
            drawn = torch.multinomial(probs[sample_rows], 1).squeeze(1).tolist()
            for r, a in zip(sample_rows, drawn):
                choice[r] = a
        if "argmax" in a_modes:
            best_a = logits.argmax(-1).tolist()
            for r, am in enumerate(a_modes):
                if am == "argmax":
                    choice[r] = best_a[r]

        plans: dict[int, list[str]] = {}
        stops: set[int] = set()
        for r, k in enumerate(active):
            ob, gm = obs[k], a_maps[r]
            target_vp = tgt_vps[r] if a_modes[r] == "teacher" else vpids[r][choice[r]]
            at_goal = train[k] and ob.viewpoint == a_eps[r].goal
            if at_goal or target_vp is None or t == max_steps - 1 or not gm.unvisited_nodes():
                stops.add(k)
                if stop_at_best:
                    best = gm.best_stop_node()
                    if best is not None and best != ob.viewpoint:
                        plans[k] = gm.path(ob.viewpoint, best)
            else:
                plans[k] = [target_vp] if a_modes[r] == "teacher" else gm.path(ob.viewpoint, target_vp)
        _execute(env, plans, stops)
        obs = env.observations
        for k in stops:
            ended[k] = True
        for k in range(b):
            ended[k] = ended[k] or obs[k].done
            if not ended[k]:
                hist[k] = histories.extend(hist[k], obs[k])
    result.loss = item_loss.sum()
    result.losses = {m: item_loss[torch.as_tensor([k for k in range(b) if modes[k] == m])].sum() for m in set(modes)}
    result.trajectories = {ep.instr_id: list(env.trajectories[ep.instr_id]) for ep in episodes}
    result.graph_maps = {ep.instr_id: gm for ep, gm in zip(episodes, gmaps)}
    return result


class _Histories:
    """Interned ids of decision histories: (instruction id, pose at each decision so far).

    Two items with the same id have built the same graph map from the same observations, so the
    policy's inputs at their next decision are identical (the twins of a training batch share one
    history until the sampled copy leaves the ground-truth path)."""

    def __init__(self):
        self._ids: dict[tuple, int] = {}

    def _intern(self, key: tuple) -> int:
        return self._ids.setdefault(key, len(self._ids))

    @staticmethod
    def pose(ob) -> tuple:
        """(scan, viewpoint, heading, elevation): what an observation's panorama tokens depend on."""
        return ob.scan, ob.viewpoint, round(ob.heading, 9), round(ob.elevation, 9)

    def start(self, text_id: str, ob) -> int:
        return self._intern((text_id, self.pose(ob)))

    def extend(self, prev: int, ob) -> int:
        return self._intern((prev, self.pose(ob)))


def twin_episodes(episodes: list[Episode], suffix: str) -> list[Episode]:
    """Copies of ``episodes`` with instr_id ``{id}{suffix}`` (so one env batch can hold an episode
    twice); the instruction cache still finds them under their own id."""
    return [
        dataclasses.replace(
            ep, instr_id=ep.instr_id + suffix, extra={**ep.extra, TEXT_ID: ep.extra.get(TEXT_ID, ep.instr_id)}
        )
        for ep in episodes
    ]
