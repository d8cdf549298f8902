"""Explain a trained policy's decisions on one episode (``textdreamer explain``, plots).

:func:`trace_episode` runs the agent greedily (``argmax``, STOP-at-best as configured: exactly the
decoding of ``textdreamer eval``) on a one-episode batch and records, per decision step t:

* the observation the policy decided on (viewpoint, heading, candidates),
* the chosen node (the next decision's viewpoint; None = STOP) and the STOP probability,
* for an ATD run: the brains' generated texts (state R_t, imagination I_t) at that observation and,
  with SGCA, its attention maps (one [Nq, Mkv] matrix per layer);
* the names of the viewpoints (:class:`~textdreamer.agents.describe.Describer`: ``kitchen (…7006)``) and,
  beside the texts, the labels the brains were trained to produce there: the imagination label (the
  candidates' condensed captions) at every step, the state label where the agent is still on the
  episode's ground-truth path (its moves so far are the path's first ones).

A decision is only ever made at an unvisited node (visited nodes are masked), so the graph map's
per-viewpoint STOP probabilities are per step. :func:`custom_episode` builds the episode of a custom
instruction (no goal); :func:`format_trace` gives the CLI's lines, :func:`step_details` the lines of a
decision shared with the episode figure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..brains.directions import candidates, snap_heading
from ..data.annotations import Episode
from ..data.root import DatasetRoot
from ..env.graph_env import NavBatchEnv
from ..errors import ConfigError, DataError
from .describe import EMPTY, Describer
from .policy import load_policy_agent
from .rollout import rollout


@dataclass
class ExplainStep:
    """One decision of the agent.

    Attributes:
        t: decision index (0-based); viewpoint / heading (radians): where it was made.
        choice: the node the agent went to next (None: STOP); hops: env moves it took to get there.
        path_index: position of ``viewpoint`` in the agent's path (its moves, stays dropped): its step
            number on the episode plot.
        stop_prob: P(STOP) of the policy at this step.
        candidates: [(neighbour viewpoint, direction word)] at the brains' snapped heading.
        state, imagination: the brains' generated texts (None where that brain is off).
        attentions: SGCA attention per layer, [Nq, Mkv] float32 (None without SGCA).
        sgca_inputs: SGCA's inputs here, (state [Ns, H], imagine [Mi, H], state_mask [Ns], imagine_mask
            [Mi]) tensors (None without SGCA): another step's state can be tried on these keys.
        name, choice_name, candidate_names: ``viewpoint``, ``choice`` and the candidates by what they are
            (``kitchen (…7006)``, ``STOP``, ``left → kitchen (…7006)``).
        on_path: the agent's moves so far are the first ones of the ground-truth path (False without one).
        state_label, imagination_label: the brains' targets here (state: on the path and collected only).
    """

    t: int
    viewpoint: str
    heading: float
    choice: str | None
    hops: int
    path_index: int
    stop_prob: float
    candidates: list[tuple[str, str]]
    state: str | None = None
    imagination: str | None = None
    attentions: list[np.ndarray] | None = None
    sgca_inputs: tuple | None = None
    name: str = ""
    choice_name: str = ""
    candidate_names: list[str] = field(default_factory=list)
    on_path: bool = False
    state_label: str | None = None
    imagination_label: str | None = None


@dataclass
class Trace:
    """A traced episode: its steps, the env trajectory [(vp, heading, elevation)], the final graph map,
    the run's ``policy.brains`` and the final viewpoint (STOP-at-best may move the agent back)."""

    episode: Episode
    steps: list[ExplainStep]
    trajectory: list[tuple[str, float, float]]
    graph_map: object
    brains: str
    observations: list = field(default_factory=list)  # per step, the Observation decided on

    @property
    def end(self) -> str:
        return self.trajectory[-1][0]


class _Recorder:
    """``step_tokens`` wrapper: keeps each step's (one-item) observations, then asks ``inner``."""

    def __init__(self, inner=None):
        self.inner, self.observations = inner, []

    def __call__(self, observations):
        if len(observations) != 1:
            raise ValueError("trace_episode runs one episode at a time")
        self.observations.append(observations[0])
        return self.inner(observations) if self.inner is not None else (None, None)


def has_sgca(cfg) -> bool:
    """Whether a PolicyConfig's injection has SGCA attention maps (brains=both, variant not parallel)."""
    return cfg.brains == "both" and cfg.sgca_variant != "parallel"


def custom_episode(
    root: DatasetRoot, scan: str, start: str, instruction: str, heading: float = 0.0, instr_id: str = "explain_0"
) -> Episode:
    """A goal-less episode of ``instruction`` from ``start``; an unknown scan or viewpoint is a DataError."""
    if scan not in root.scans:
        raise DataError(root.path / "connectivity" / "scans.txt", scan, "unknown scan")
    if start not in root.graph(scan):
        raise DataError(root.graph_file(scan), start, f"not a viewpoint of scan {scan}")
    if not instruction.strip():
        raise ConfigError("explain: --instruction is empty")
    if not math.isfinite(heading):
        raise ConfigError(f"explain: --heading {heading} is not a finite angle (radians)")
    return Episode(
        instr_id=instr_id,
        scan=scan,
        path=[start],
        heading=float(heading),
        instruction=instruction.strip(),
        path_id=instr_id,
        has_goal=False,
    )


def trace_episode(
    agent,
    root: DatasetRoot,
    episode: Episode,
    texts: bool = True,
    max_steps: int | None = None,
    dataset: str | None = None,
) -> Trace:
    """Run ``agent`` (a :class:`~textdreamer.agents.policy.PolicyAgent`) greedily on ``episode`` and record
    every decision; ``texts``: also generate the brains' texts (one batched ``generate`` per brain) and
    their labels (``dataset``: the annotation set whose collected state labels are read)."""
    cfg = agent.cfg
    steps_cap = max_steps or cfg.max_steps
    if steps_cap < 1:
        raise ConfigError(f"explain: --max-steps must be >= 1, got {steps_cap}")
    rec = _Recorder(agent.brains)
    attentions: list[list[np.ndarray]] = []
    sgca_inputs: list[tuple] = []
    inj = agent.model.injection
    hook = None

    def keep(m, _i, _o):
        attentions.append([a[0].float().cpu().numpy() for a in m.last_attentions])
        sgca_inputs.append(tuple(x[0] if x is not None else None for x in m.last_sgca_inputs))

    if inj is not None and has_sgca(cfg):
        inj.record = True
        hook = inj.register_forward_hook(keep)
    env = NavBatchEnv(root, agent.features, max_steps=None)
    try:
        with torch.no_grad():
            res = rollout(
                agent.model.eval(),
                env,
                [episode],
                agent.texts,
                "argmax",
                steps_cap,
                stop_at_best=cfg.stop_at_best,
                step_tokens=rec,
            )
    finally:
        if hook is not None:
            hook.remove()
            inj.record = False
    gm = res.graph_maps[episode.instr_id]
    traj = res.trajectories[episode.instr_id]
    obs = rec.observations
    vps = [o.viewpoint for o in obs]
    assert vps == gm.visit_order and len(set(vps)) == len(vps), "a decision was made twice at one viewpoint"
    path = [vp for k, (vp, _, _) in enumerate(traj) if k == 0 or vp != traj[k - 1][0]]
    at = []  # path index of each decision (decisions happen in path order)
    for vp in vps:
        k = at[-1] if at else 0
        while path[k] != vp:
            k += 1
        at.append(k)
    generated = agent.brains.generate(obs) if texts and agent.brains is not None and obs else {}
    graph, scan, describe = root.graph(episode.scan), episode.scan, Describer(root)
    steps = []
    for t, o in enumerate(obs):
        nxt = vps[t + 1] if t + 1 < len(vps) else None
        k = at[t]
        cands = candidates(graph, o.viewpoint, snap_heading(o.heading))
        s = ExplainStep(
            t=t,
            viewpoint=o.viewpoint,
            heading=o.heading,
            choice=nxt,
            hops=at[t + 1] - k if nxt is not None else 0,
            path_index=k,
            stop_prob=gm.stop_probs[o.viewpoint],
            candidates=cands,
            state=generated["state"][t] if "state" in generated else None,
            imagination=generated["imagination"][t] if "imagination" in generated else None,
            attentions=attentions[t] if attentions else None,
            sgca_inputs=sgca_inputs[t] if sgca_inputs else None,
            name=describe.name(scan, o.viewpoint, path[k - 1] if k else None, o.heading),
            choice_name=describe.name(scan, nxt, path[at[t + 1] - 1] if nxt is not None else None),
            candidate_names=describe.candidates(scan, o.viewpoint, cands),
            on_path=episode.has_goal and path[: k + 1] == episode.path[: k + 1],
        )
        if s.state is not None and s.on_path and dataset is not None:
            s.state_label = describe.state_label(dataset, episode.instr_id, k)
        if s.imagination is not None:
            s.imagination_label = describe.imagination_label(scan, cands)
        steps.append(s)
    return Trace(episode, steps, traj, gm, cfg.brains, observations=obs)


def step_details(trace: Trace, s: ExplainStep) -> list[tuple[str, str]]:
    """(what, text) lines below a decision of an ATD trace: the named candidates, then each brain's
    text beside its label (or why there is none)."""
    out = [("candidates", ", ".join(s.candidate_names) or "none")]
    if not trace.episode.has_goal:
        no_state = "(none: a custom instruction has no ground-truth path)"
    elif not s.on_path:
        no_state = "(none: off the ground-truth path)"
    else:
        no_state = "(not collected: textdreamer labels collect --brain state)"
    for kind, text, label, missing in (
        ("state", s.state, s.state_label, no_state),
        ("imagination", s.imagination, s.imagination_label, "(none: the root has no captions)"),
    ):
        if text is not None:
            out += [(kind, text or EMPTY), (f"{kind} label", missing if label is None else label)]
    return out


def format_trace(trace: Trace, run: str | Path = "") -> list[str]:
    """The lines ``textdreamer explain`` prints: a header, then per step the decision, P(STOP) and the texts."""
    ep = trace.episode
    lines = [
        f"run {run} (policy.brains={trace.brains}); scan {ep.scan}, start {ep.start}, heading {ep.heading:.2f} rad",
        f"instruction: {ep.instruction}",
    ]
    if trace.brains == "none":
        lines.append("this run has no brains (policy.brains=none): only nodes and STOP probabilities")
    for s in trace.steps:
        what = "STOP" if s.choice is None else f"-> {s.choice_name}" + (f" ({s.hops} hops)" if s.hops > 1 else "")
        lines.append(
            f"step {s.t}: at {s.name} (heading {math.degrees(s.heading):.0f} deg): {what}   P(STOP)={s.stop_prob:.3f}"
        )
        if trace.brains != "none":
            lines += [f"  {w + ':':<19}{text}" for w, text in step_details(trace, s)]
    moved = trace.end != (trace.steps[-1].viewpoint if trace.steps else ep.start)
    end = next((s.name for s in trace.steps if s.viewpoint == trace.end), trace.end)
    lines.append(
        f"end: {end}, viewpoint {trace.end}, after {len(trace.steps)} decisions"
        + (" (STOP-at-best: back to the visited node with the highest P(STOP))" if moved else "")
    )
    return lines


def explain(
    run: str | Path,
    root: DatasetRoot | str | Path,
    scan: str,
    start: str,
    instruction: str,
    heading: float = 0.0,
    max_steps: int | None = None,
) -> Trace:
    """Load the run's policy on ``root`` and trace the custom instruction from ``start``."""
    root = root if isinstance(root, DatasetRoot) else DatasetRoot(root)
    episode = custom_episode(root, scan, start, instruction, heading)
    agent = load_policy_agent(run, root)
    try:
        return trace_episode(agent, root, episode, max_steps=max_steps)
    finally:
        if agent.brains is not None:
            agent.brains.close()
