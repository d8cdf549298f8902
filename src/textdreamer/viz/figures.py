"""Paper figures of trained runs (matplotlib, Agg, PNG).

* :func:`attention_maps` / :func:`plot_attention` (paper Fig. 3): the SGCA attention of an ATD policy
  at one decision step of an episode, one matrix per layer. Rows are the query tokens (the state's
  with ``left_to_right``, the imagination's with ``right_to_left``), columns the key tokens; both
  are labelled ``q0..q{n-1}`` (the brain's Q-Former queries) followed by the brain's prompt tokens
  (its tokenizer on its prompt, as the LM encoder saw them).
* :func:`val_curves` / :func:`plot_curves` (paper Fig. 4): SR and SPL over training iterations from
  the ``val`` events of runs' ``metrics.jsonl`` (e.g. baseline vs ATD).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..agents.explain import has_sgca, trace_episode
from ..agents.policy import load_policy_agent, resolve_checkpoint
from ..brains.inputs import Sample
from ..checkpoint import read_meta
from ..data.jsonio import read_json  # noqa: E402
from ..data.root import DatasetRoot  # noqa: E402
from ..errors import ConfigError, DataError  # noqa: E402
from ..train.run_log import METRICS_FILE, val_records
from .episode import find_episode


@dataclass
class AttentionMaps:
    """SGCA attention at one decision step.

    Attributes:
        layers: per SGCA layer, [Nq, Mkv] float32 (each row sums to 1).
        rows, cols: Nq and Mkv token labels; row_kind / col_kind: which brain gives them.
        instr_id, instruction, step (decision index), viewpoint, choice (None: STOP), stop_prob.
    """

    layers: list[np.ndarray]
    rows: list[str]
    cols: list[str]
    row_kind: str
    col_kind: str
    instr_id: str
    instruction: str
    step: int
    viewpoint: str
    choice: str | None
    stop_prob: float


def prompt_token_labels(brain, observer, observation) -> list[str]:
    """Labels of a brain's encoder states at ``observation``: ``q0..q{n-1}`` then the prompt tokens."""
    inp = observer.batch(
        [Sample(observation.instruction, observation.scan, observation.viewpoint, observation.heading)]
    )
    ids, mask = brain._prompt_ids(inp)  # the prompt ids exactly as brain.encode builds them
    tokens = brain.tokenizer.convert_ids_to_tokens(ids[0][mask[0].bool()].tolist())
    return [f"q{i}" for i in range(brain.num_queries)] + [t.replace("\u2581", "_") for t in tokens]


def attention_maps(
    run: str | Path, root: DatasetRoot | str | Path, dataset: str, split: str, instr_id: str, step: int
) -> AttentionMaps:
    """Decode ``instr_id`` greedily with the ATD run's policy and return the SGCA attention of decision ``step``.

    A run without SGCA attention (``policy.brains`` other than both, or ``sgca_variant=parallel``) or a
    step the episode did not reach is a ConfigError.
    """
    root = root if isinstance(root, DatasetRoot) else DatasetRoot(root)
    episode = find_episode(root, dataset, split, instr_id)
    agent = load_policy_agent(run, root)
    try:
        cfg = agent.cfg
        if not has_sgca(cfg):
            raise ConfigError(
                f"{run}: no SGCA attention to plot (policy.brains={cfg.brains}, "
                f"sgca_variant={cfg.sgca_variant}; needs brains=both and a non-parallel variant)"
            )
        trace = trace_episode(agent, root, episode, texts=False)
        if not 0 <= step < len(trace.steps):
            raise ConfigError(f"--step {step}: episode {instr_id} has decision steps 0..{len(trace.steps) - 1}")
        s, ob = trace.steps[step], trace.observations[step]
        query_kind = "state" if cfg.sgca_variant == "left_to_right" else "imagination"
        key_kind = "imagination" if query_kind == "state" else "state"
        src = agent.brains
        labels = {  # oracle serving has no brain prompts: tokens are numbered
            k: prompt_token_labels(src.brains[k], src.observer, ob) if k in src.brains else []
            for k in (query_kind, key_kind)
        }
    finally:
        if agent.brains is not None:
            agent.brains.close()
    nq, mk = s.attentions[0].shape
    rows = labels[query_kind] if len(labels[query_kind]) == nq else [str(i) for i in range(nq)]
    cols = labels[key_kind] if len(labels[key_kind]) == mk else [str(i) for i in range(mk)]
    return AttentionMaps(
        s.attentions,
        rows,
        cols,
        query_kind,
        key_kind,
        instr_id,
        episode.instruction,
        step,
        s.viewpoint,
        s.choice,
        s.stop_prob,
    )


def plot_attention(maps: AttentionMaps, out: str | Path) -> Path:
    """One heat map per SGCA layer (rows: query tokens, columns: key tokens) with a colour bar each."""
    nq, mk = maps.layers[0].shape
    cell = 0.09  # inches per token
    w, h = max(4.0, mk * cell) + 1.6, max(3.0, nq * cell) + 1.2
    n = len(maps.layers)
    fig, axes = plt.subplots(1, n, figsize=(w * n, h + 0.8), squeeze=False)
    font = 4.5 if max(nq, mk) > 40 else 6.5
    for layer, (ax, a) in enumerate(zip(axes[0], maps.layers)):
        im = ax.imshow(a, aspect="auto", cmap="viridis", vmin=0.0, vmax=float(a.max()) or 1.0, interpolation="nearest")
        ax.set_xticks(range(mk))
        ax.set_xticklabels(maps.cols, rotation=90, fontsize=font)
        ax.set_yticks(range(nq))
        ax.set_yticklabels(maps.rows, fontsize=font)
        ax.set_xlabel(f"{maps.col_kind} tokens (keys)", fontsize=8)
        ax.set_ylabel(f"{maps.row_kind} tokens (queries)", fontsize=8)
        ax.set_title(f"SGCA layer {layer + 1}", fontsize=9)
        bar = fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02)
        bar.ax.tick_params(labelsize=6)
        bar.set_label("attention", fontsize=7)
    choice = "STOP" if maps.choice is None else f"-> {maps.choice}"
    fig.suptitle(
        f"{maps.instr_id} step {maps.step} at {maps.viewpoint} ({choice}, P(STOP) {maps.stop_prob:.2f}): "
        f"{maps.instruction}"[:220],
        fontsize=8,
    )
    fig.tight_layout()
    return _save(fig, out, dpi=200)


def _init_source(run: Path) -> tuple[Path, int] | None:
    """(source run, iteration of the checkpoint it started from) of a run trained with
    ``train.init_from`` a run directory that still has its metrics; else None."""
    run_file = run / "run.json"
    if not run_file.is_file():
        return None
    src = read_json(run_file).get("config", {}).get("train", {}).get("init_from")
    if not src or not (Path(src) / METRICS_FILE).is_file():
        return None
    return Path(src), int(read_meta(resolve_checkpoint(src)).get("iteration", 0))


def val_curves(run: str | Path, split: str) -> dict[str, list[float]]:
    """{iteration, SR, SPL: lists} of the run's ``val`` events on ``split`` (in iteration order; a
    validation repeated at one iteration, e.g. after a resume, keeps its last record). A run that
    started from another run (``train.init_from``) continues that run's curve: its points up to the
    checkpoint it started from, then this run's, shifted by that iteration."""
    src = _init_source(Path(run))
    if src is not None:
        before, start = val_curves(src[0], split), src[1]
        own = _own_curves(run, split)
        keep = [i for i, it in enumerate(before["iteration"]) if it <= start]
        return {
            k: [before[k][i] for i in keep] + ([it + start for it in own[k]] if k == "iteration" else own[k])
            for k in ("iteration", "SR", "SPL")
        }
    return _own_curves(run, split)


def _own_curves(run: str | Path, split: str) -> dict[str, list[float]]:
    path = Path(run) / METRICS_FILE
    by_iter = {it: recs[split] for it, recs in val_records(run).items() if split in recs}
    for rec in by_iter.values():
        missing = [k for k in ("SR", "SPL") if k not in rec]
        if missing:
            raise DataError(path, f"line {rec['_line']}", f"val record without {', '.join(missing)}")
    if not by_iter:
        raise DataError(path, split, "no val events for this split")
    its = sorted(by_iter)
    return {
        "iteration": its,
        "SR": [float(by_iter[i]["SR"]) for i in its],
        "SPL": [float(by_iter[i]["SPL"]) for i in its],
    }


def plot_curves(runs: list[str | Path], split: str, out: str | Path, labels: list[str] | None = None) -> Path:
    """SR and SPL (percent) over iterations on ``split``, one line per run (labels default to the run names)."""
    if labels and len(labels) != len(runs):
        raise ConfigError(f"--label given {len(labels)} times for {len(runs)} runs")
    labels = labels or [Path(r).name or str(r) for r in runs]
    curves = [val_curves(r, split) for r in runs]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, metric in zip(axes, ("SR", "SPL")):
        for c, label in zip(curves, labels):
            ax.plot(c["iteration"], c[metric], marker="o", ms=3, lw=1.4, label=label)
        ax.set_xlabel("iteration", fontsize=9)
        ax.set_ylabel(f"{metric} (%)", fontsize=9)
        ax.set_title(f"{metric} on {split}", fontsize=10)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out, dpi=160)


def _save(fig, out: str | Path, dpi: int) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
