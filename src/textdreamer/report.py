"""The report of ``textdreamer run``: ``DIR/report.json`` and ``DIR/report.md``.

A Table-1-style table on val_seen and val_unseen for the reference agents and the trained policies,
stage 1 (the LM's held-out loss, each brain's best validation), the zero-shot table on R2R roots, the
stage-2 step cost of baseline and ATD, the figures, and the wall time and status of every stage.
"""

from __future__ import annotations

import json
from pathlib import Path

from .data.jsonio import read_json, write_json_atomic
from .train.run_log import read_events

TABLE_METRICS = ("TL", "NE", "OSR", "SR", "SPL")
SPLITS = ("val_seen", "val_unseen")


def write_report(
    out: Path,
    *,
    title: str,
    dataset: str,
    root: Path,
    preset: str,
    seed: int,
    table: dict,
    zero_shot: dict | None,
    stages: list,
    policy_dirs: dict[str, Path],
    brain_dirs: dict[str, Path],
    lm_dir: Path,
) -> dict:
    """Write ``out/report.json`` and ``out/report.md``; return the report dict. ``stages`` are the
    pipeline's stages (``name``, ``seconds``, ``skipped``), in order."""
    result = {
        "title": title,
        "dataset": dataset,
        "root": str(root),
        "preset": preset,
        "seed": seed,
        "table": table,
        "zero_shot": zero_shot,
        "training": {label: _training_summary(d) for label, d in policy_dirs.items()},
        "step_cost": step_cost(policy_dirs),
        "stages": {s.name: {"seconds": round(s.seconds, 2), "skipped": s.skipped} for s in stages},
        "brains": {k: _brain_summary(d) for k, d in brain_dirs.items()},
        "lm": _json_or_none(lm_dir / "pretrain_metrics.json", ("heldout_loss", "unigram_baseline", "steps")),
        "figures": sorted(str(p) for p in (out / "figures").glob("*.png")),
        "viewer": "figures/viewer.html" if (out / "figures" / "viewer.html").is_file() else None,
    }
    write_json_atomic(out / "report.json", result, indent=2)
    (out / "report.md").write_text(format_report(table, stages, title, result))
    return result


def format_report(table: dict, stages: list, title: str, result: dict | None = None) -> str:
    head = "| agent | " + " | ".join(f"{s} {m}" for s in SPLITS for m in TABLE_METRICS) + " |"
    lines = [
        f"# {title}",
        "",
        "TL and NE in metres; OSR, SR, SPL in percent.",
        "",
        head,
        "|" + "---|" * (1 + len(SPLITS) * len(TABLE_METRICS)),
    ]
    for label, per_split in table.items():
        cells = [f"{per_split[s][m]:.2f}" for s in SPLITS for m in TABLE_METRICS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    result = result or {}
    if result.get("lm") or result.get("brains"):
        lines += ["", "## Stage 1", ""]
        if result.get("lm"):
            lm = result["lm"]
            lines.append(
                f"- embedded LM: held-out span-corruption loss {lm['heldout_loss']:.3f} nats "
                f"(unigram baseline {lm['unigram_baseline']:.3f}) after {lm['steps']} steps"
            )
        for kind, b in (result.get("brains") or {}).items():
            if b and b.get("val_loss") is not None:
                lines.append(
                    f"- {kind} brain (LM: {b.get('lm', '?')}): {b.get('val_split', 'val_unseen')} loss "
                    f"{b['val_loss']:.3f}, token accuracy {100 * b['val_token_acc']:.1f}% after {b['step']} steps"
                )
    if result.get("zero_shot"):
        cols = {"REVERIE": ("OSR", "SR", "SPL"), "R4R": ("SR", "SPL", "nDTW", "sDTW", "CLS")}
        zs = result["zero_shot"]
        head = [(ds, m) for ds in zs for m in cols.get(ds, TABLE_METRICS)]
        lines += [
            "",
            "## Zero-shot on val_unseen (trained on R2R)",
            "",
            "| agent | " + " | ".join(f"{ds} {m}" for ds, m in head) + " |",
            "|" + "---|" * (1 + len(head)),
        ]
        for label in next(iter(zs.values())):
            lines.append(f"| {label} | " + " | ".join(f"{zs[ds][label][m]:.2f}" for ds, m in head) + " |")
    training = {k: v for k, v in (result.get("training") or {}).items() if v}
    if training:
        lines += ["", "## Stage 2", ""]
        for label, t in training.items():
            start = (
                f"fine-tuned from {t['init_from']} (iteration {t['init_iteration']})"
                if t.get("init_from")
                else "from scratch"
            )
            lines.append(f"- {label}: {t['iterations']} iterations {start}")
    cost = result.get("step_cost") or {}
    if cost.get("ratio") is not None:
        hits = ", ".join(
            f"{k.removeprefix('cache_hit_rate_')} {v:.2f}"
            for k, v in cost["ATD"].items()
            if k.startswith("cache_hit_rate") and v is not None
        )
        lines += [
            "",
            "## Stage 2 step cost",
            "",
            f"- seconds per training iteration (validation excluded{', while both trained' if cost.get('window') else ''}): baseline {cost['baseline']['s_per_iter']:.3f}, "
            f"ATD {cost['ATD']['s_per_iter']:.3f} ({cost['ratio']:.2f}x)"
            + (f"; ATD cache hit rate {hits}" if hits else ""),
        ]
    if result.get("figures"):
        lines += ["", "## Figures", ""] + [f"- {f}" for f in result["figures"]]
    if result.get("viewer"):  # relative to report.md; opens offline from file://
        lines += [
            "",
            f"Episode viewer (open in a browser, step with the arrow keys): [{result['viewer']}]({result['viewer']})",
        ]
    lines += ["", "## Stages", "", "| stage | wall time (s) | status |", "|---|---|---|"]
    lines += [f"| {s.name} | {s.seconds:.1f} | {'skipped (up to date)' if s.skipped else 'ran'} |" for s in stages]
    return "\n".join(lines) + "\n"


def step_cost(policy_dirs: dict[str, Path]) -> dict:
    """Seconds per training iteration of each policy (mean ``step_s`` of its train records: the
    iterations alone, no validation), the ATD/baseline ratio, and ATD's last cache hit rates.

    Run side by side, the two policies share the machine only while both train: the means are taken
    over the records logged while both were running (``window`` in Unix seconds), so that neither is
    timed on a machine the other has left; without an overlap, over all records."""
    recs = {
        label: [r for r in read_events(d) if r.get("event") == "train" and "step_s" in r]
        for label, d in policy_dirs.items()
    }
    recs = {k: v for k, v in recs.items() if v}
    window = None
    if len(recs) > 1 and all("time" in r for v in recs.values() for r in v):
        lo, hi = max(v[0]["time"] for v in recs.values()), min(v[-1]["time"] for v in recs.values())
        if all(sum(lo <= r["time"] <= hi for r in v) for v in recs.values()):
            window = [lo, hi]
            recs = {k: [r for r in v if lo <= r["time"] <= hi] for k, v in recs.items()}
    out: dict = {"window": window}
    for label, rs in recs.items():
        out[label] = {
            "s_per_iter": sum(r["step_s"] for r in rs) / len(rs),
            "records": len(rs),
            **{k: v for k, v in rs[-1].items() if k.startswith("cache_hit_rate")},
        }
    if "baseline" in out and "ATD" in out:
        out["ratio"] = out["ATD"]["s_per_iter"] / out["baseline"]["s_per_iter"]
    return out


def _training_summary(run_dir: Path) -> dict | None:
    """{iterations, init_from, init_iteration} of a policy run (None when it has no run.json)."""
    from .agents.policy import init_source  # (torch: not when the CLI parser loads)

    run_file = run_dir / "run.json"
    if not run_file.is_file():
        return None
    out = {"iterations": read_json(run_file).get("config", {}).get("train", {}).get("iterations"), "init_from": None}
    src = init_source(run_dir)
    if src is not None:
        out["init_from"], out["init_iteration"] = src
    return out


def _json_or_none(path: Path, keys: tuple[str, ...]) -> dict | None:
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    return {k: d.get(k) for k in keys}


def _lm_name(state: dict) -> str:
    """The LM behind a brain, in words: a packaged LLM by name (``smollm2``), else its kind and folder name."""
    lm, kind = str(state.get("lm") or "?"), state.get("lm_kind") or "?"
    return lm if "/" not in lm else f"{kind} {Path(lm).name}"


def _brain_summary(brain_dir: Path) -> dict | None:
    """Best validation of a trained brain (loss and token accuracy on its ``brain.val_split`` labels;
    val_unseen for brains trained before that default became val_seen)."""
    st = _json_or_none(brain_dir / "state.json", ("step", "best", "wall_s", "config", "lm", "lm_kind"))
    if st is None or not st.get("best"):
        return st and {k: v for k, v in st.items() if k != "config"}
    best = st["best"]
    return {
        "step": st["step"],
        "val_split": (st.get("config") or {}).get("val_split", "val_unseen"),
        "lm": _lm_name(st),
        "val_loss": best.get("val_loss"),
        "val_token_acc": best.get("val_token_acc"),
        "wall_s": st.get("wall_s"),
    }
