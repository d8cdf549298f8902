"""Paper figures of trained runs (matplotlib, Agg, PNG).

* :func:`attention_maps` / :func:`plot_attention` (paper Fig. 3): the SGCA attention of an ATD policy
  at several decision steps of an episode side by side (the state differs from step to step), one
  matrix per layer and step. Rows are the query tokens (the state's with ``left_to_right``, the
  imagination's with ``right_to_left``), labelled with their step (``t1 q0``), columns the key tokens;
  both are ``q0..q{n-1}`` (the brain's Q-Former queries) followed by the brain's prompt tokens (its
  tokenizer on its prompt, as the LM encoder saw them), where the tokens of a candidate's direction
  word are labelled with the candidate (``left → kitchen (…7006)``). Each panel's title gives its
  largest row difference and the figure's title the largest of all (``max row difference 0.000``:
  every query token attends alike, which the figure then says). A last row of panels shows each step's
  keys attended by another plotted step's state (the counterfactual: does the state steer SGCA?), with
  its ``state steering`` (:func:`state_steering`) in the panel's and the figure's titles.
* :func:`val_curves` / :func:`plot_curves` (paper Fig. 4): SR and SPL over training iterations from
  the ``val`` events of runs' ``metrics.jsonl`` (e.g. baseline vs ATD).
"""

from __future__ import annotations

import re
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ..agents.explain import has_sgca, trace_episode
from ..agents.policy import init_source, load_policy_agent
from ..brains.inputs import Sample
from ..data.root import DatasetRoot  # noqa: E402
from ..errors import ConfigError, DataError  # noqa: E402
from ..train.run_log import METRICS_FILE, val_records
from .episode import find_episode


@dataclass
class StepAttention:
    """SGCA attention at one decision step.

    Attributes:
        step: decision index; name / choice_name: where it was made and where it went (``kitchen (…7006)``,
            ``STOP``); stop_prob: P(STOP) there.
        layers: per SGCA layer, [Nq, Mkv] float32 (each row sums to 1).
        rows, cols: Nq and Mkv token labels (rows carry the step: ``t1 q0``; a key token spelling a
            candidate's direction word names the candidate: ``left → kitchen (…7006)``).
        swapped_from, swapped, swapped_rows: the counterfactual: these keys attended by the state of step
            ``swapped_from`` (per layer [Ns', Mkv], rows labelled ``t0 q0``); steering: the largest change
            of the mean query row it makes (:func:`state_steering`). None: one step plotted, or the
            imagination gives the queries (``sgca_variant=right_to_left``).
    """

    step: int
    name: str
    choice_name: str
    stop_prob: float
    layers: list[np.ndarray]
    rows: list[str]
    cols: list[str]
    swapped_from: int | None = None
    swapped: list[np.ndarray] | None = None
    swapped_rows: list[str] = field(default_factory=list)
    steering: float | None = None

    def row_difference(self, layer: int) -> float:
        """The largest difference between two rows of a layer's map, over the columns (0: every query
        token attends alike)."""
        a = self.layers[layer]
        return float((a.max(0) - a.min(0)).max()) if a.size else 0.0


@dataclass
class AttentionMaps:
    """SGCA attention of an episode at one or more decision steps (side by side in the figure).

    Attributes:
        steps: one :class:`StepAttention` per plotted step, in step order.
        row_kind / col_kind: which brain gives the queries / keys; instr_id, instruction: the episode.
        notes: what the reader should know, e.g. that a prompt was cut before its candidates.
    """

    steps: list[StepAttention]
    row_kind: str
    col_kind: str
    instr_id: str
    instruction: str
    notes: list[str] = field(default_factory=list)

    def step_difference(self) -> float | None:
        """The largest difference between two plotted steps' maps of one layer, over the query rows both
        have and the key columns with the same token at the same place (the prompts' shared part); None:
        fewer than two steps. 0 when the policy attends alike wherever it is."""
        diffs = []
        for i, a in enumerate(self.steps):
            for b in self.steps[i + 1 :]:
                cols = [m for m, (x, y) in enumerate(zip(a.cols, b.cols)) if x == y]
                nq = min(a.layers[0].shape[0], b.layers[0].shape[0])
                diffs += [float(np.abs(x[:nq, cols] - y[:nq, cols]).max()) for x, y in zip(a.layers, b.layers) if cols]
        return max(diffs) if diffs else None


def prompt_token_groups(
    brain, observer, observation, candidate_names: list[str] | None = None
) -> tuple[list[str], list[int], str | None]:
    """A brain's encoder states at ``observation`` in readable groups: (group labels, the group of each
    state, note). Groups: the Q-Former queries ``q0..q{n-1}``, ``[system prompt]``, each instruction word,
    each candidate's direction word (labelled with ``candidate_names``, in candidate order), ``[task
    prompt]`` (the rest) and ``</s>``; a fixed part's label gives its token count (``[system prompt: 98
    tokens]``: its column sums that many tokens' attention). The note says when ``brain.max_prompt_tokens`` cut the instruction
    or the candidates off the prompt."""
    o = observation
    words = brain.prompt_candidates(observer.batch([Sample(o.instruction, o.scan, o.viewpoint, o.heading)]))[0]
    tokens = brain.prompt_tokens(observation.instruction, words)
    names = candidate_names or words
    spans = [(m.end(), m.group()) for m in re.finditer(r"\S+", observation.instruction)]
    keys: dict[tuple, str] = {("q", i): f"q{i}" for i in range(brain.num_queries)}
    order = list(keys)
    for t in tokens:
        if t.candidate >= 0:
            key, label = ("candidate", t.candidate), names[t.candidate]
        elif t.part == 1:
            w = next((k for k, (end, _) in enumerate(spans) if t.start < end), len(spans) - 1)
            key, label = ("word", w), spans[w][1]
        else:
            key, label = ("part", t.part), ("[system prompt]", "", "[task prompt]", "</s>")[t.part]
        keys.setdefault(key, label)
        order.append(key)
    for part in (0, 2):  # the prompt's fixed parts: how many tokens their column sums
        if (n := order.count(("part", part))) > 1:
            keys["part", part] = f"{keys['part', part][:-1]}: {n} tokens]"
    index = {key: k for k, key in enumerate(keys)}
    lost = ["instruction"] if all(t.part != 1 for t in tokens) else []
    if brain.kind == "imagination" and words and all(t.candidate < 0 for t in tokens):
        lost.append("candidates")
    note = None
    if lost:
        note = (
            f"the {brain.kind} prompt is cut at brain.max_prompt_tokens={brain.cfg.max_prompt_tokens}: "
            f"no {' or '.join(lost)} token reaches its LM"
        )
    return list(keys.values()), [index[key] for key in order], note


def group_attention(a: np.ndarray, rows: list[int], cols: list[int]) -> np.ndarray:
    """[Nq, Mkv] attention over token groups: the mean of a group's query rows, the sum over a group's key
    columns (rows still sum to 1)."""
    r = np.zeros((max(rows) + 1, a.shape[0]), dtype=np.float32)
    r[rows, np.arange(a.shape[0])] = 1.0
    c = np.zeros((a.shape[1], max(cols) + 1), dtype=np.float32)
    c[np.arange(a.shape[1]), cols] = 1.0
    return (r / r.sum(1, keepdims=True)) @ a @ c


DEFAULT_STEPS = 4  # decision steps plotted when none are asked for


def attention_maps(
    run: str | Path,
    root: DatasetRoot | str | Path,
    dataset: str,
    split: str,
    instr_id: str,
    steps: int | list[int] | None = None,
) -> AttentionMaps:
    """Decode ``instr_id`` greedily with the ATD run's policy and return the SGCA attention of decision
    ``steps`` (one index or several; default: the first ``DEFAULT_STEPS``).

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
        n = len(trace.steps)
        wanted = list(range(min(n, DEFAULT_STEPS))) if steps is None else [steps] if isinstance(steps, int) else steps
        if not wanted:
            raise ConfigError("plot attention: no decision step asked for")
        bad = [k for k in wanted if not 0 <= k < n]
        if bad:
            raise ConfigError(f"--step {bad[0]}: episode {instr_id} has decision steps 0..{n - 1}")
        query_kind = "state" if cfg.sgca_variant == "left_to_right" else "imagination"
        key_kind = "imagination" if query_kind == "state" else "state"
        src = agent.brains
        notes, groups = {}, {}
        wanted = sorted(set(wanted))
        for k in wanted:
            s, ob = trace.steps[k], trace.observations[k]
            groups[k] = {}
            for kind, n in zip((query_kind, key_kind), s.attentions[0].shape):
                labels, of, note = (
                    prompt_token_groups(src.brains[kind], src.observer, ob, s.candidate_names)
                    if kind in src.brains
                    else ([], [], None)
                )
                if len(of) != n:  # oracle serving or pooled tokens (policy.brain_tokens): numbered
                    labels, of = [str(i) for i in range(n)], list(range(n))
                groups[k][kind] = labels, of
                notes.update({note: None} if note else {})
        out = []
        for i, k in enumerate(wanted):
            s = trace.steps[k]
            (rows, row_of), (cols, col_of) = groups[k][query_kind], groups[k][key_kind]
            layers = [group_attention(a, row_of, col_of) for a in s.attentions]
            step = StepAttention(k, s.name, s.choice_name, s.stop_prob, layers, [f"t{k} {r}" for r in rows], cols)
            if query_kind == "state" and len(wanted) > 1:  # the state of the step before (the first: after)
                j = wanted[i - 1] if i else wanted[1]
                swapped = swap_state(agent.model.injection, trace.steps[j].sgca_inputs, s.sgca_inputs)
                j_rows, j_row_of = groups[j]["state"]
                masks = [
                    None if m is None else m.cpu().numpy() for m in (s.sgca_inputs[2], trace.steps[j].sgca_inputs[2])
                ]
                step.swapped_from, step.steering = j, state_steering(s.attentions, swapped, *masks)
                step.swapped = [group_attention(a, j_row_of, col_of) for a in swapped]
                step.swapped_rows = [f"t{j} {r}" for r in j_rows]
            out.append(step)
    finally:
        if agent.brains is not None:
            agent.brains.close()
    return AttentionMaps(out, query_kind, key_kind, instr_id, episode.instruction, list(notes))


def swap_state(injection, other: tuple, own: tuple) -> list[np.ndarray]:
    """SGCA attention (per layer [Ns', Mi]) of one step's imagination keys ``own`` attended by another
    step's state ``other`` (each ``ExplainStep.sgca_inputs``: state [Ns, H], imagine [Mi, H], their masks)."""
    state, _, state_mask, _ = other
    _, imagine, _, imagine_mask = own
    with torch.no_grad():
        _, _, maps = injection.sgca(
            state[None],
            imagine[None],
            None if state_mask is None else state_mask[None],
            None if imagine_mask is None else imagine_mask[None],
        )
    return [a[0].float().cpu().numpy() for a in maps]


def state_steering(
    own: list[np.ndarray],
    swapped: list[np.ndarray],
    own_rows: np.ndarray | None = None,
    swapped_rows: np.ndarray | None = None,
) -> float:
    """How much the state steers SGCA: the largest change, over layers and key tokens, of the mean query
    row (the attention the state as a whole gives each key; ``*_rows``: bool masks of the real query rows)
    when another step's state attends these keys (0: the keys are attended alike whatever the state)."""

    def mean_row(a, rows):
        return (a if rows is None else a[rows]).mean(0)

    return max(float(np.abs(mean_row(a, own_rows) - mean_row(b, swapped_rows)).max()) for a, b in zip(own, swapped))


def plot_attention(maps: AttentionMaps, out: str | Path) -> Path:
    """Heat maps of SGCA attention: one column of panels per step, one row per layer (rows: query token
    groups, columns: key token groups), and a last row with each step's keys under another step's state
    (when computed); each panel's title gives its largest row difference (or state steering), the
    figure's title the largest over all panels (and between steps) and says so when every row is identical."""
    nq = max(s.layers[0].shape[0] for s in maps.steps)
    mk = max(s.layers[0].shape[1] for s in maps.steps)
    n_layers, n_steps = len(maps.steps[0].layers), len(maps.steps)
    swaps = any(s.swapped for s in maps.steps)  # a last row of panels: the last layer, another step's state
    cell = 0.14 if max(nq, mk) <= 60 else 0.09  # inches per token group
    font = 6.0 if cell > 0.1 else 4.5
    w, h = max(3.0, mk * cell) + 2.6, max(2.5, nq * cell) + 2.4  # tick labels, titles, colour bar
    fig_w = w * n_steps
    title = attention_title(maps, int(fig_w * 14))
    top = 0.25 + 0.16 * (title.count("\n") + 1)  # inches of the figure's title
    n_rows = n_layers + swaps
    fig, axes = plt.subplots(n_rows, n_steps, figsize=(fig_w, h * n_rows + top), squeeze=False)
    for j, s in enumerate(maps.steps):
        panels = [
            (
                a,
                s.rows,
                f"at step {s.step}",
                f"SGCA layer {layer + 1}, max row difference {s.row_difference(layer):.3f}",
            )
            for layer, a in enumerate(s.layers)
        ]
        if s.swapped:
            panels.append(
                (
                    s.swapped[-1],
                    s.swapped_rows,
                    f"of step {s.swapped_from}",
                    f"layer {n_layers}, these keys with step {s.swapped_from}'s state: steering {s.steering:.3f}",
                )
            )
        for r in range(n_rows):
            ax = axes[r, j]
            if r >= len(panels):
                ax.axis("off")
                continue
            a, rows, of_step, what = panels[r]
            im = ax.imshow(
                a, aspect="auto", cmap="viridis", vmin=0.0, vmax=float(a.max()) or 1.0, interpolation="nearest"
            )
            ax.set_xticks(range(a.shape[1]))
            ax.set_xticklabels(s.cols, rotation=90, fontsize=font)
            ax.set_yticks(range(a.shape[0]))
            ax.set_yticklabels(rows, fontsize=font)
            ax.set_xlabel(f"{maps.col_kind} tokens (keys) at step {s.step}", fontsize=7)
            ax.set_ylabel(f"{maps.row_kind} tokens (queries) {of_step}", fontsize=7)
            ax.set_title(f"step {s.step}: {s.name} -> {s.choice_name}, P(STOP) {s.stop_prob:.2f}\n{what}", fontsize=7)
            bar = fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02)
            bar.ax.tick_params(labelsize=6)
            bar.set_label("attention", fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - top / fig.get_figheight()))
    return _save(fig, out, dpi=200 if fig_w * fig.get_figheight() < 150 else 120)


def attention_title(maps: AttentionMaps, width: int) -> str:
    """The figure's title: the episode, the largest row (and step) difference, wrapped to ``width``."""
    rows = max(s.row_difference(k) for s in maps.steps for k in range(len(s.layers)))
    between = maps.step_difference()
    head = f"{maps.instr_id}, SGCA attention at steps {', '.join(str(s.step) for s in maps.steps)}: "
    head += f"max row difference {rows:.3f}" + (" (every row identical)" if rows < 5e-4 else "")
    if between is not None:
        head += f", max difference between steps (shared tokens) {between:.3f}" + (
            " (identical)" if between < 5e-4 else ""
        )
    steering = [s.steering for s in maps.steps if s.steering is not None]
    if steering:
        head += f", state steering (a step's keys with another step's state, mean query row) {max(steering):.3f}" + (
            " (none: the state does not change what is attended)" if max(steering) < 5e-4 else ""
        )
    text = ". ".join([head, *(n[0].upper() + n[1:] for n in maps.notes), maps.instruction])
    return "\n".join(textwrap.wrap(text, width=width))


def _init_source(run: Path) -> tuple[Path, int] | None:
    """(source run, iteration it started from) of a run trained ``train.init_from`` a run directory that
    still has its metrics (and is not the run itself); else None."""
    src = init_source(run)
    if src is None or src[1] is None or not (Path(src[0]) / METRICS_FILE).is_file():
        return None
    if Path(src[0]).resolve() == run.resolve():
        return None  # (a run exported over its own source starts its curve with itself)
    return Path(src[0]), src[1]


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
