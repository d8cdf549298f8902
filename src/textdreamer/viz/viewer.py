"""``textdreamer view``: one self-contained HTML file (inline SVG, JS and CSS; no network) to step through
traced episodes in a browser.

Each episode is a :class:`~textdreamer.agents.explain.Trace` (:func:`~textdreamer.agents.explain.trace_episode`,
the greedy decoding of ``textdreamer eval``) turned into plain data by :func:`episode_view`: the house
graph per floor with its rooms named, the ground-truth and the agent's path, and per decision the
policy's scores over its actions (STOP and every unvisited node of its graph map, recorded from
``GraphPolicy.navigate`` while the trace runs), P(STOP), the instruction part the state brain's text
names (``now: ...``, matched to a clause of :func:`~textdreamer.brains.aligner.split_instruction`), the
brains' texts beside their labels (:func:`~textdreamer.agents.explain.step_details`) and the SGCA
attention of each layer over readable token groups (:func:`~textdreamer.viz.figures.prompt_token_groups`).
:func:`write_viewer` writes the page; a step slider (and the arrow keys) moves through the decisions.
"""

from __future__ import annotations

import html
import json
import re
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from ..agents.describe import Describer
from ..agents.explain import custom_episode, step_details, trace_episode
from ..agents.policy import load_policy_agent
from ..brains.aligner import split_instruction
from ..data.root import DatasetRoot
from ..errors import ConfigError
from ..eval.scorer import score
from .episode import AGENT_COLOUR, GOAL_COLOUR, GT_COLOUR, _floors, find_episode
from .figures import group_attention, prompt_token_groups
from .house import ROOM_COLOURS
from .viewer_page import PAGE, SCRIPT, STYLE

PANEL_PX = 420  # the largest side of one floor's map, in pixels
WORD = re.compile(r"[a-z]+")
STOPWORDS = {"a", "an", "the", "and", "then", "to", "of", "in", "on", "at", "by", "into", "you", "your"}


@contextmanager
def recorded_scores(model):
    """Keep, per ``navigate`` call of ``model``, ``{viewpoint or None (STOP): probability}`` over the
    allowed actions of the first item (a trace runs one episode, one call per decision)."""
    calls: list[dict] = []
    navigate = model.navigate

    def keep(text, node_img, graph, *args, **kwargs):
        out = navigate(text, node_img, graph, *args, **kwargs)
        probs = torch.softmax(out.logits[0].detach().float(), -1).tolist()
        allowed = graph.action_mask[0].tolist()
        calls.append({vp: p for vp, p, ok in zip(graph.vpids[0], probs, allowed) if ok})
        return out

    model.navigate = keep
    try:
        yield calls
    finally:
        del model.navigate


def current_part(instruction: str, state_text: str | None) -> list[int] | None:
    """[start, end] of the instruction clauses (:func:`split_instruction`) the ``now:`` part of a state text
    covers: the clause whose content words it holds most, widened to its neighbours held as well (at
    least half of each clause's words); None: no ``now:`` part, or no clause half held."""
    m = re.search(r"now:\s*([^;]*)", state_text or "")
    said = _content(m.group(1)) if m else set()
    if not said:
        return None
    spans = split_instruction(instruction)
    held = [len(w & said) / len(w) if (w := _content(instruction[a:b])) else 0.0 for a, b in spans]
    best = max(range(len(spans)), key=held.__getitem__)
    if held[best] < 0.5:
        return None
    lo = hi = best
    while lo > 0 and held[lo - 1] >= 0.5:
        lo -= 1
    while hi + 1 < len(spans) and held[hi + 1] >= 0.5:
        hi += 1
    return [spans[lo][0], spans[hi][1]]


def _content(text: str) -> set[str]:
    return {w for w in WORD.findall(text.lower()) if w not in STOPWORDS}


def _attention(agent, trace, k: int) -> dict | None:
    """The SGCA maps of decision ``k`` over token groups (queries x keys, one matrix per layer)."""
    s = trace.steps[k]
    if not s.attentions:
        return None
    src, ob = agent.brains, trace.observations[k]
    query = "state" if agent.cfg.sgca_variant == "left_to_right" else "imagination"
    groups = []
    for kind, n in zip((query, "imagination" if query == "state" else "state"), s.attentions[0].shape):
        labels, of, _ = (
            prompt_token_groups(src.brains[kind], src.observer, ob, s.candidate_names)
            if kind in getattr(src, "brains", {})
            else ([], [], None)
        )
        groups.append((labels, of) if len(of) == n else ([str(i) for i in range(n)], list(range(n))))
    (rows, row_of), (cols, col_of) = groups
    layers = [group_attention(a, row_of, col_of) for a in s.attentions]
    return {
        "rows": rows,
        "cols": cols,
        "row_kind": query,
        "col_kind": "imagination" if query == "state" else "state",
        "layers": [np.round(a, 4).tolist() for a in layers],
        "row_difference": [round(float((a.max(0) - a.min(0)).max()), 4) if a.size else 0.0 for a in layers],
    }


def _house(root: DatasetRoot, scan: str, describe: Describer) -> dict:
    """Nodes (pixel positions per floor panel, room colour and name), edges and room labels of a scan."""
    g = root.graph(scan)
    floor, vtype, n_floors = _floors(root, scan, g)
    pos = g.positions[:, :2]
    panels, nodes = [], [None] * g.num_nodes
    x0 = 0.0
    for f in range(n_floors):
        on = np.nonzero(floor == f)[0]
        lo, hi = (pos[on].min(0), pos[on].max(0)) if len(on) else (np.zeros(2), np.ones(2))
        scale = min(PANEL_PX / max(float((hi - lo).max()), 1.0), 60.0)
        w, h = (hi - lo) * scale + 40
        for i in on:
            x, y = (pos[i] - lo) * scale + 20
            nodes[i] = {"x": round(x0 + float(x), 1), "y": round(float(h - y), 1), "floor": f}
        title = f"{scan} floor {f}" if n_floors > 1 else scan
        panels.append({"x": x0, "w": float(w), "h": float(h), "scale": scale, "title": title})
        x0 += float(w) + 20
    for i, vp in enumerate(g.viewpoints):
        what = describe.what(scan, vp)
        colour = ROOM_COLOURS.get(vtype[i] or what, "#cccccc")
        nodes[i].update(id=vp, what=what, name=describe.name(scan, vp), colour=colour)
    edges = [[i, int(j)] for i in range(g.num_nodes) for j in g.neighbors[i] if j > i and floor[j] == floor[i]]
    rooms = []
    info = root.rooms.get(scan)
    if info:  # SYN: each room named once, at the middle of its viewpoints
        by_room: dict[str, list[int]] = {}
        for i, vp in enumerate(g.viewpoints):
            if vp in info["viewpoints"]:
                by_room.setdefault(info["viewpoints"][vp]["room"], []).append(i)
        for idx in by_room.values():
            rooms.append(
                {
                    "name": describe.what(scan, g.viewpoints[idx[0]]),
                    "x": round(float(np.mean([nodes[i]["x"] for i in idx])), 1),
                    "y": round(float(np.mean([nodes[i]["y"] for i in idx])) - 10, 1),
                }
            )
    return {"nodes": nodes, "edges": edges, "rooms": rooms, "panels": panels, "height": max(p["h"] for p in panels)}


def episode_view(agent, root: DatasetRoot, trace, scores: list[dict], title: str, metrics: dict | None = None) -> dict:
    """Plain data of one traced episode for the page (see the module docstring)."""
    ep = trace.episode
    describe = Describer(root)
    g = root.graph(ep.scan)
    house = _house(root, ep.scan, describe)
    idx = {vp: i for i, vp in enumerate(g.viewpoints)}
    agent_path = [
        idx[vp] for k, (vp, _, _) in enumerate(trace.trajectory) if k == 0 or vp != trace.trajectory[k - 1][0]
    ]
    gt = [idx[vp] for vp in ep.path] if ep.has_goal else [idx[ep.start]]
    if not house["rooms"]:  # no room layout (real scans): the viewpoints of both paths named on the map
        house["rooms"] = [
            {"name": house["nodes"][i]["what"], "x": house["nodes"][i]["x"], "y": house["nodes"][i]["y"] - 8}
            for i in dict.fromkeys(gt + agent_path)
        ]
    steps = []
    for k, s in enumerate(trace.steps):
        near = {nb: name for (nb, _), name in zip(s.candidates, s.candidate_names)}
        actions = [
            {
                "node": None if vp is None else idx[vp],
                "name": "STOP" if vp is None else near.get(vp) or describe.name(ep.scan, vp),
                "p": round(p, 4),
                "chosen": vp == s.choice,
            }
            for vp, p in sorted(scores[k].items(), key=lambda kv: -kv[1])
        ]
        details = step_details(trace, s) if trace.brains != "none" else []
        steps.append(
            {
                "t": s.t,
                "node": idx[s.viewpoint],
                "path_index": s.path_index,
                "name": s.name,
                "choice_name": s.choice_name,
                "hops": s.hops,
                "stop_prob": round(s.stop_prob, 4),
                "actions": actions,
                "details": [[w, t] for w, t in details],
                "now": current_part(ep.instruction, s.state),
                "now_label": current_part(ep.instruction, s.state_label),
                "attention": _attention(agent, trace, k),
            }
        )
    return {
        "title": title,
        "instr_id": ep.instr_id,
        "scan": ep.scan,
        "instruction": ep.instruction,
        "heading": ep.heading,
        "has_goal": ep.has_goal,
        "brains": trace.brains,
        "metrics": {k: round(float(v), 4) for k, v in (metrics or {}).items() if isinstance(v, int | float)},
        "house": house,
        "gt": gt,
        "agent": agent_path,
        "end": idx[trace.end],
        "steps": steps,
    }


def _trace(agent, root: DatasetRoot, episode, dataset: str | None, max_steps: int | None = None):
    with recorded_scores(agent.model) as scores:
        trace = trace_episode(agent, root, episode, dataset=dataset, max_steps=max_steps)
    return trace, scores


@contextmanager
def _loaded(run, root: DatasetRoot):
    agent = load_policy_agent(run, root)
    try:
        yield agent
    finally:
        if agent.brains is not None:
            agent.brains.close()


def view_episodes(
    run: str | Path,
    root: DatasetRoot | str | Path,
    dataset: str,
    split: str,
    instr_ids: list[str] | None = None,
    episodes: int = 3,
) -> list[dict]:
    """Trace ``instr_ids`` (default: the split's first ``episodes``) with the run's policy, score them and
    return their views."""
    root = root if isinstance(root, DatasetRoot) else DatasetRoot(root)
    eps = [find_episode(root, dataset, split, i) for i in instr_ids] if instr_ids else root.episodes(dataset, split)
    eps = eps if instr_ids else eps[:episodes]
    if not eps:
        raise ConfigError(f"view: no episode asked for in {dataset} {split} (--episodes {episodes})")
    with _loaded(run, root) as agent:
        traced = [(ep, *_trace(agent, root, ep, dataset)) for ep in eps]
        walked = {ep.instr_id: [t[0] for t in trace.trajectory] for ep, trace, _ in traced if ep.has_goal}
        per = score(root, dataset, split, walked, allow_partial=True)[1] if walked else {}
        title = f"{dataset} {split}, {Path(run).name}"
        views = [episode_view(agent, root, tr, sc, title, per.get(ep.instr_id)) for ep, tr, sc in traced]
    return views


def view_instruction(
    run: str | Path,
    root: DatasetRoot | str | Path,
    scan: str,
    start: str,
    instruction: str,
    heading: float = 0.0,
    max_steps: int | None = None,
) -> list[dict]:
    """The view of the ``explain`` trace of a typed instruction from ``start`` (no ground truth)."""
    root = root if isinstance(root, DatasetRoot) else DatasetRoot(root)
    episode = custom_episode(root, scan, start, instruction, heading)
    with _loaded(run, root) as agent:
        trace, scores = _trace(agent, root, episode, None, max_steps)
        return [episode_view(agent, root, trace, scores, f"explain, {Path(run).name}")]


def write_viewer(views: list[dict], out: str | Path, title: str = "textdreamer episodes") -> Path:
    """Write the page of ``views`` to ``out`` (one file: data, script and style inline)."""
    data = json.dumps({"episodes": views, "colours": {"gt": GT_COLOUR, "agent": AGENT_COLOUR, "goal": GOAL_COLOUR}})
    page = (
        PAGE.replace("__TITLE__", html.escape(title))
        .replace("__STYLE__", STYLE)
        .replace("__SCRIPT__", SCRIPT)
        .replace("__DATA__", data.replace("</", "<\\/"))
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return out
