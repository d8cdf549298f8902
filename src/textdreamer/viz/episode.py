"""Plot one episode of a trained policy: the house graph, the ground-truth path, the agent's path
with step numbers, the 3 m success circle around the goal, and the instruction with the scores.

``plot_episode(root, dataset, split, run, instr_id, out)`` decodes the episode greedily with the
run's policy (``textdreamer eval`` decoding: STOP-at-best as configured), scores it with the
reference scorer and draws one panel per floor. Viewpoints the agent's graph map knew at the end
are ringed (visited: filled ring; seen but unvisited: hollow), so backtracking over the partial graph
is visible. For an ATD run (and for ``textdreamer explain --plot``) a text panel on the right lists
each decision: its step number on the map, where it was made and the chosen node (by what they are:
``kitchen (…7006)``) or STOP, P(STOP), the named candidates and the brains' state and imagination texts,
each beside the label it was trained to produce (:func:`~textdreamer.agents.explain.step_details`);
every line is wrapped to the panel's width. A goal-less episode (a custom instruction) has no ground
truth drawn.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from ..agents.explain import step_details, trace_episode
from ..agents.policy import load_policy_agent
from ..data.annotations import Episode, annotation_file  # noqa: E402
from ..data.root import DatasetRoot  # noqa: E402
from ..errors import DataError  # noqa: E402
from ..eval.scorer import score
from .house import ROOM_COLOURS, _floor_of_heights  # noqa: E402

GT_COLOUR = "#2ca02c"
AGENT_COLOUR = "#1f5fbf"
GOAL_COLOUR = "#d62728"


TEXT_PANEL_W = 6.5  # inches of the per-step text panel
TEXT_FONT = 6.0  # points (monospace) of the text panel
TEXT_LINE = TEXT_FONT * 1.3 / 72  # inches per text line
CHAR_W = 0.62 * TEXT_FONT / 72  # inches per monospace character (DejaVu Sans Mono: 0.602 em)
INFO_LINE = 0.17  # inches per line of the title and instruction below the maps


def run_episode(root: DatasetRoot, run: str | Path, episode: Episode, dataset: str | None = None):
    """The :class:`~textdreamer.agents.explain.Trace` of the run's greedy policy on ``episode`` (its brains
    serve the policy and, for an ATD run, their texts and labels are given per step; ``dataset``: the
    annotation set whose state labels are read)."""
    agent = load_policy_agent(run, root)
    try:
        return trace_episode(agent, root, episode, dataset=dataset)
    finally:
        if agent.brains is not None:
            agent.brains.close()


def step_text_lines(trace, width: int) -> list[tuple[str, bool]]:
    """(line, is_header) of the text panel, every line at most ``width`` characters; each decision is
    numbered as its viewpoint on the map."""
    out = []
    for s in trace.steps:
        head = f"{s.path_index}: {s.name} -> {s.choice_name}   P(STOP) {s.stop_prob:.2f}"
        head += f"  ({s.hops} hops)" if s.hops > 1 else ""
        out += [(line, True) for line in textwrap.wrap(head, width=width, subsequent_indent="   ")]
        for what, text in step_details(trace, s) if trace.brains != "none" else []:
            wrapped = textwrap.wrap(f"{what}: {text}", width=width - 2, subsequent_indent=" " * (len(what) + 2))
            out += [("  " + line, False) for line in wrapped]
    return out


def _floors(root: DatasetRoot, scan: str, g) -> tuple[np.ndarray, list[str], int]:
    info = root.rooms.get(scan)
    if info is not None:
        return (
            np.array([info["viewpoints"][v]["floor"] for v in g.viewpoints]),
            [info["viewpoints"][v]["type"] for v in g.viewpoints],
            int(info["floors"]),
        )
    fl = _floor_of_heights(g.positions[:, 2])
    return fl, [""] * g.num_nodes, int(fl.max()) + 1


def _step_labels(ax, pos, idx, floor, f, colour, offset, text_colour="white"):
    """Number the steps of a path at its nodes; repeated visits of one node share a label."""
    at: dict[int, list[int]] = {}
    for k, i in enumerate(idx):
        if floor[i] == f:
            at.setdefault(i, []).append(k)
    for i, ks in at.items():
        ax.annotate(
            ",".join(map(str, ks)),
            pos[i, :2],
            xytext=offset,
            textcoords="offset points",
            fontsize=6.5,
            ha="center",
            va="center",
            color=text_colour,
            fontweight="bold",
            zorder=9,
            bbox=dict(boxstyle="round,pad=0.18", fc=colour, ec="none", alpha=0.9),
        )


def plot_episode_figure(
    root: DatasetRoot,
    episode: Episode,
    trajectory,
    metrics: dict | None,
    out: str | Path,
    graph_map=None,
    title: str = "",
    trace=None,
) -> Path:
    """Draw the figure of one episode (ground truth + ``trajectory``) to ``out``; ``trace``: a
    :class:`~textdreamer.agents.explain.Trace` whose decisions are drawn as a text panel on the right."""
    g = root.graph(episode.scan)
    floor, vtype, n_floors = _floors(root, episode.scan, g)
    pos = g.positions
    gt = [g.idx(v) for v in (episode.path if episode.has_goal else episode.path[:1])]
    agent = [g.idx(s[0]) for s in trajectory]
    agent = [i for k, i in enumerate(agent) if k == 0 or i != agent[k - 1]]  # stays are not steps
    span = np.ptp(pos[:, :2], axis=0) if g.num_nodes > 1 else np.ones(2)
    panel_w = float(np.clip(0.45 * max(span), 5.0, 9.0))
    maps_w = panel_w * n_floors
    fig_w = maps_w + (TEXT_PANEL_W if trace is not None else 0.0)
    head = f"{episode.instr_id}" + (f"  ({title})" if title else "")
    if metrics:
        head += "   " + "  ".join(
            f"{k} {metrics[k]:.2f}" if k in ("NE", "TL") else f"{k} {100 * metrics[k]:.0f}"
            for k in ("SR", "SPL", "NE", "TL", "nDTW")
            if k in metrics
        )
    info = textwrap.wrap(head, width=int(fig_w * 15)) + textwrap.wrap(episode.instruction, width=int(fig_w * 15))
    text_w = TEXT_PANEL_W - 0.35  # inches the panel's lines may take
    text_lines = step_text_lines(trace, int(text_w / CHAR_W)) if trace is not None else []
    # top 12% for the legend, the info lines and 0.5 in below the maps; the text panel spans the maps' height
    fig_h = max(panel_w * 0.95 + 1.4, (len(text_lines) * TEXT_LINE + INFO_LINE * len(info) + 0.9) / 0.88)
    fig = plt.figure(figsize=(fig_w, fig_h))
    bottom = min(0.45, (0.5 + INFO_LINE * len(info)) / fig_h)
    grid = fig.add_gridspec(1, n_floors, left=0.6 / fig_w, right=(maps_w - 0.15) / fig_w, top=0.88, bottom=bottom)
    axes = [fig.add_subplot(grid[0, f]) for f in range(n_floors)]
    if trace is not None:
        text_ax = fig.add_axes((maps_w / fig_w + 0.2 / fig_w, bottom, text_w / fig_w, 0.88 - bottom))
        text_ax.axis("off")
    known_visited = set(graph_map.visited_nodes()) if graph_map is not None else set()
    known_seen = set(graph_map.unvisited_nodes()) if graph_map is not None else set()
    for f, ax in enumerate(axes):
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x (m)", fontsize=7)
        ax.set_ylabel("y (m)", fontsize=7)
        ax.set_title(f"{episode.scan} floor {f}" if n_floors > 1 else episode.scan, fontsize=8)
        on = np.nonzero(floor == f)[0]
        for i in on:
            for j in g.neighbors[i]:
                if j > i and floor[j] == f:
                    ax.plot(pos[[i, j], 0], pos[[i, j], 1], color="#bbbbbb", lw=0.6, zorder=1)
        cols = [ROOM_COLOURS.get(vtype[i], "#cccccc") for i in on]
        ax.scatter(pos[on, 0], pos[on, 1], s=16, c=cols, edgecolors="#666666", linewidths=0.4, zorder=2)
        for i in on:  # the agent's graph map at the end
            vp = g.viewpoints[i]
            if vp in known_visited or vp in known_seen:
                ax.scatter(
                    [pos[i, 0]],
                    [pos[i, 1]],
                    s=70,
                    facecolors="none",
                    edgecolors=AGENT_COLOUR,
                    linewidths=1.0 if vp in known_visited else 0.5,
                    linestyles="-" if vp in known_visited else "--",
                    zorder=3,
                )
        goal = gt[-1]
        if episode.has_goal and floor[goal] == f:
            ax.add_patch(Circle(pos[goal, :2], 3.0, fill=False, ls=":", lw=1.0, ec=GOAL_COLOUR, zorder=2))
        for path, colour, lw, alpha in ((gt, GT_COLOUR, 5.0, 0.45), (agent, AGENT_COLOUR, 1.6, 1.0)):
            for a, b in zip(path[:-1], path[1:]):
                if floor[a] == f and floor[b] == f:
                    if colour == AGENT_COLOUR:
                        ax.annotate(
                            "",
                            xy=pos[b, :2],
                            xytext=pos[a, :2],
                            zorder=6,
                            arrowprops=dict(arrowstyle="-|>", color=colour, lw=lw, shrinkA=4, shrinkB=4),
                        )
                    else:
                        ax.plot(
                            pos[[a, b], 0],
                            pos[[a, b], 1],
                            color=colour,
                            lw=lw,
                            alpha=alpha,
                            solid_capstyle="round",
                            zorder=4,
                        )
        if floor[gt[0]] == f:
            ax.scatter([pos[gt[0], 0]], [pos[gt[0], 1]], s=150, marker="*", c=GT_COLOUR, edgecolors="k", zorder=7)
            h = episode.heading
            ax.annotate(
                "",
                xy=(pos[gt[0], 0] + 0.8 * np.sin(h), pos[gt[0], 1] + 0.8 * np.cos(h)),
                xytext=pos[gt[0], :2],
                zorder=7,
                arrowprops=dict(arrowstyle="-|>", color="k", lw=1.0),
            )
        if episode.has_goal and floor[goal] == f:
            ax.scatter([pos[goal, 0]], [pos[goal, 1]], s=90, marker="o", c=GOAL_COLOUR, edgecolors="k", zorder=7)
        end = agent[-1]
        if floor[end] == f:
            ax.scatter([pos[end, 0]], [pos[end, 1]], s=110, marker="X", c=AGENT_COLOUR, edgecolors="k", zorder=8)
        if episode.has_goal:
            _step_labels(ax, pos, gt, floor, f, GT_COLOUR, (-9, 9))
        _step_labels(ax, pos, agent, floor, f, AGENT_COLOUR, (9, -9))
        ax.margins(0.08)
    legend = [
        Line2D([], [], color=GT_COLOUR, lw=5, alpha=0.45, label="ground truth (step numbers top-left)"),
        Line2D([], [], color=AGENT_COLOUR, lw=1.6, marker=">", label="agent (step numbers bottom-right)"),
        Line2D([], [], ls="", marker="*", ms=10, mfc=GT_COLOUR, mec="k", label="start (arrow: heading)"),
        Line2D([], [], ls="", marker="o", ms=7, mfc=GOAL_COLOUR, mec="k", label="goal (dotted: 3 m)"),
        Line2D([], [], ls="", marker="X", ms=8, mfc=AGENT_COLOUR, mec="k", label="agent stops"),
        Line2D([], [], ls="", marker="o", ms=8, mfc="none", mec=AGENT_COLOUR, label="agent's graph map"),
    ]
    if not episode.has_goal:  # a custom instruction: no ground truth, no goal
        legend = [legend[1], legend[2], legend[4], legend[5]]
    fig.legend(handles=legend, loc="upper center", ncol=3, fontsize=7, frameon=False, bbox_to_anchor=(0.5, 0.995))
    for k, line in enumerate(info):
        fig.text(
            0.02,
            (0.05 + INFO_LINE * (len(info) - k)) / fig_h,
            line,
            fontsize=7.5,
            va="top",
            fontweight="bold" if k == 0 else "normal",
        )
    if trace is not None:
        text_ax.set_title("decisions (number = agent step on the map)", fontsize=8, loc="left")
        line_ax = TEXT_LINE / (fig_h * (0.88 - bottom))
        for k, (line, header) in enumerate(text_lines or [("no decisions", True)]):
            text_ax.text(
                0.0,
                1.0 - line_ax * k,
                line,
                transform=text_ax.transAxes,
                fontsize=TEXT_FONT,
                va="top",
                family="monospace",
                fontweight="bold" if header else "normal",
                color=AGENT_COLOUR if header else "#222222",
            )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=160)
    plt.close(fig)
    return out


def find_episode(root: DatasetRoot, dataset: str, split: str, instr_id: str) -> Episode:
    ep = next((e for e in root.episodes(dataset, split) if e.instr_id == instr_id), None)
    if ep is None:
        raise DataError(annotation_file(root.path, dataset, split), instr_id, "no such instr_id")
    return ep


def plot_episode(root: DatasetRoot, dataset: str, split: str, run: str | Path, instr_id: str, out: str | Path) -> Path:
    """Decode ``instr_id`` with the run's policy, score it, and write the figure."""
    episode = find_episode(root, dataset, split, instr_id)
    trace = run_episode(root, run, episode, dataset)
    metrics = None
    if episode.has_goal:
        _, per = score(root, dataset, split, {instr_id: [s[0] for s in trace.trajectory]}, allow_partial=True)
        metrics = per[instr_id]
    return plot_trace(
        root, trace, out, metrics, title=f"{dataset} {split}, {Path(run).name}", texts=trace.brains != "none"
    )


def plot_trace(
    root: DatasetRoot, trace, out: str | Path, metrics: dict | None = None, title: str = "", texts: bool = True
) -> Path:
    """The episode figure of a :class:`~textdreamer.agents.explain.Trace`, with its per-step text panel
    unless ``texts`` is False."""
    return plot_episode_figure(
        root,
        trace.episode,
        trace.trajectory,
        metrics,
        out,
        graph_map=trace.graph_map,
        title=title,
        trace=trace if texts else None,
    )
