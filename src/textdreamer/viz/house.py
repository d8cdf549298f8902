"""Plot a house: its navigation graph per floor, rooms coloured by type, objects, and one episode.

``plot_house(root, scan, out)`` draws one panel per floor side by side (x/y in metres): room
rectangles and viewpoints coloured by room type (legend), room names, object labels, graph edges
(stairs edges between floors as stair markers), non-included viewpoints as hollow markers. With an
episode, its path is drawn with numbered steps (start in green, goal in red) and the instruction,
split into its sub-instructions with their spans, is wrapped under the panels.

SYN roots carry ``rooms.json``; for other roots (real MP3D) only the graph is drawn, with floors
split by camera height.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch, Rectangle  # noqa: E402

from ..data.annotations import Episode  # noqa: E402
from ..data.jsonio import read_json  # noqa: E402
from ..data.root import DatasetRoot  # noqa: E402
from ..errors import DataError  # noqa: E402

ROOM_COLOURS = {
    "entryway": "#8dd3c7",
    "hallway": "#d9d9d9",
    "living room": "#fdb462",
    "kitchen": "#fb8072",
    "dining room": "#ffed6f",
    "bedroom": "#80b1d3",
    "bathroom": "#bebada",
    "office": "#b3de69",
    "laundry room": "#ccebc5",
    "garage": "#bc80bd",
    "closet": "#fccde5",
    "gym": "#e5c494",
    "stairs": "#a6761d",
    "outside": "#ffffff",
}


def _floor_of_heights(z: np.ndarray) -> np.ndarray:
    """Floor index per viewpoint from camera heights (gaps over 2 m start a new floor)."""
    order = np.argsort(z)
    floors = np.zeros(len(z), dtype=int)
    f = 0
    for a, b in zip(order[:-1], order[1:]):
        if z[b] - z[a] > 2.0:
            f += 1
        floors[b] = f
    return floors


# Offsets (points) tried for an object label, in order of preference.
_OFFSETS = [(3, 2), (3, -7), (-3, 2), (-3, -7), (3, 8), (3, -13), (-3, 8), (-3, -13)]


def _declutter(fig, fixed, movable) -> None:
    """Move each movable annotation to the first offset whose box overlaps no label placed so far."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    placed = [t.get_window_extent(renderer) for t in fixed]
    for t in movable:
        best, best_hits = None, None
        for dx, dy in _OFFSETS:
            t.set_position((dx, dy))
            t.set_ha("left" if dx > 0 else "right")
            bb = t.get_window_extent(renderer).expanded(1.05, 1.1)
            hits = sum(bb.overlaps(p) for p in placed)
            if best_hits is None or hits < best_hits:
                best, best_hits = (dx, dy, bb), hits
            if hits == 0:
                break
        dx, dy, bb = best
        t.set_position((dx, dy))
        t.set_ha("left" if dx > 0 else "right")
        placed.append(bb)


def plot_house(root: DatasetRoot, scan: str, out: str | Path, episode: Episode | None = None) -> Path:
    """Write the PNG of ``scan`` (optionally with ``episode``) to ``out``; returns the path."""
    if scan not in root.scans:
        raise DataError(root.path / "connectivity" / "scans.txt", scan, "unknown scan")
    g = root.graph(scan)
    info = root.rooms.get(scan)
    if info is not None:
        vp_floor = np.array([info["viewpoints"][v]["floor"] for v in g.viewpoints])
        vp_type = [info["viewpoints"][v]["type"] for v in g.viewpoints]
        n_floors = int(info["floors"])
    else:
        vp_floor = _floor_of_heights(g.positions[:, 2])
        vp_type = ["hallway"] * g.num_nodes
        n_floors = int(vp_floor.max()) + 1
    pos = g.positions
    extent = float(np.ptp(pos[:, :2], axis=0).max()) if g.num_nodes > 1 else 1.0
    panel_w = min(10.0, max(6.0, 0.33 * extent))  # inches per floor: bigger houses get bigger panels
    fig_w = panel_w * n_floors
    fig, axes = plt.subplots(1, n_floors, figsize=(fig_w, 1.1 * panel_w + 0.6), squeeze=False)
    axes = axes[0]
    types_used = set()
    labels, obj_labels = [], []  # room names (fixed) and object labels (moved to avoid overlaps)
    for f, ax in enumerate(axes):
        ax.set_title(f"{scan} — floor {f}", fontsize=9)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x (m)", fontsize=7)
        ax.set_ylabel("y (m)", fontsize=7)
        if info is not None:
            for rid, r in sorted(info["rooms"].items()):
                if r["floor"] != f:
                    continue
                x0, y0, x1, y1 = r["bounds"]
                col = ROOM_COLOURS.get(r["type"], "#eeeeee")
                types_used.add(r["type"])
                ax.add_patch(
                    Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=col, alpha=0.35, edgecolor="#555555", lw=0.8)
                )
                name = r["type"].replace(" ", "\n") if x1 - x0 < 3 else r["type"]
                labels.append(
                    ax.text(
                        x0 + 0.08,
                        y1 - 0.08,
                        f"{name}\n({rid})",
                        fontsize=5.5,
                        va="top",
                        ha="left",
                        color="#222222",
                        fontweight="bold",
                        zorder=4,
                    )
                )
                for o in sorted(r["objects"].values(), key=lambda o: (o["position"][1], o["position"][0])):
                    ox, oy = o["position"][:2]
                    ax.plot(ox, oy, marker="s", ms=2.5, color="#444444", zorder=3)
                    obj_labels.append(
                        ax.annotate(
                            o["label"],
                            (ox, oy),
                            xytext=(3, 2),
                            textcoords="offset points",
                            fontsize=4.5,
                            color="#333333",
                            zorder=4,
                        )
                    )
        on = np.nonzero(vp_floor == f)[0]
        for i in on:
            for j in g.neighbors[i]:
                if j > i and vp_floor[j] == f:
                    ax.plot(pos[[i, j], 0], pos[[i, j], 1], color="#777777", lw=0.6, zorder=1)
                elif vp_floor[j] != f:
                    ax.plot(pos[i, 0], pos[i, 1], marker="^", ms=7, color="#a6761d", mfc="none", zorder=2)
        cols = [ROOM_COLOURS.get(vp_type[i], "#999999") for i in on]
        ax.scatter(pos[on, 0], pos[on, 1], s=22, c=cols, edgecolors="#222222", linewidths=0.5, zorder=5)
        if info is not None:  # non-included viewpoints (outside the graph)
            conn = read_json(root.graph_file(scan))
            for e in conn:
                if not e["included"] and info["viewpoints"].get(e["image_id"], {}).get("floor", 0) == f:
                    ax.scatter(
                        [e["pose"][3]],
                        [e["pose"][7]],
                        s=18,
                        facecolors="none",
                        edgecolors="#888888",
                        linewidths=0.6,
                        zorder=5,
                    )
        ax.autoscale_view()
        ax.margins(0.06)
    text_lines = []
    if episode is not None:
        idx = [g.idx(v) for v in episode.path]
        for f, ax in enumerate(axes):
            for a, b in zip(idx[:-1], idx[1:]):
                if vp_floor[a] == f and vp_floor[b] == f:
                    ax.annotate(
                        "",
                        xy=pos[b, :2],
                        xytext=pos[a, :2],
                        zorder=6,
                        arrowprops=dict(arrowstyle="->", color="#d62728", lw=1.6),
                    )
            for k, i in enumerate(idx):
                if vp_floor[i] != f:
                    continue
                col = "#2ca02c" if k == 0 else "#d62728" if k == len(idx) - 1 else "#ffffff"
                ax.scatter([pos[i, 0]], [pos[i, 1]], s=95, c=col, edgecolors="#d62728", linewidths=1.2, zorder=7)
                ax.text(
                    pos[i, 0],
                    pos[i, 1],
                    str(k),
                    fontsize=6,
                    ha="center",
                    va="center",
                    zorder=8,
                    color="#000000",
                    fontweight="bold",
                )
            if vp_floor[idx[0]] == f:  # the start heading
                h = episode.heading
                ax.annotate(
                    "",
                    xy=(pos[idx[0], 0] + 0.9 * np.sin(h), pos[idx[0], 1] + 0.9 * np.cos(h)),
                    xytext=pos[idx[0], :2],
                    zorder=7,
                    arrowprops=dict(arrowstyle="-|>", color="#2ca02c", lw=1.4),
                )
        text_lines.append(f"{episode.instr_id}: " + episode.instruction)
        for s in episode.sub_instructions or []:
            text_lines.append(f"  steps {s['span'][0]}-{s['span'][1]}: {s['text']}")
    handles = [Patch(facecolor=ROOM_COLOURS.get(t, "#eee"), edgecolor="#555", label=t) for t in sorted(types_used)]
    if handles:
        fig.legend(
            handles=handles,
            loc="upper center",
            ncol=min(7, len(handles)),
            fontsize=6.5,
            frameon=False,
            bbox_to_anchor=(0.5, 0.995),
        )
    wrapped = []
    for line in text_lines:
        wrapped.extend(textwrap.wrap(line, width=int(fig_w * 17), subsequent_indent="      "))
    line_h = 0.15 / fig.get_figheight()  # 0.15 inch per text line, as a fraction of the figure height
    bottom = 0.06 + line_h * len(wrapped)
    fig.subplots_adjust(left=0.06, right=0.98, top=0.9, bottom=min(0.5, bottom + 0.04), wspace=0.15)
    for k, line in enumerate(wrapped):
        fig.text(0.02, bottom - line_h * (k + 1), line, fontsize=7, family="monospace", va="top")
    _declutter(fig, labels, obj_labels)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=170)
    plt.close(fig)
    return out
