"""Explain a trained policy's decisions on one episode (``textdreamer explain``, plots).

:func:`trace_episode` runs the agent greedily (``argmax``, STOP-at-best as configured: exactly the
decoding of ``textdreamer eval``) on a one-episode batch and records, per decision step t:

* the observation the policy decided on (viewpoint, heading, candidates),
* the chosen node (the next decision's viewpoint; None = STOP) and the STOP probability,
* for an ATD run: the brains' generated texts (state R_t, imagination I_t) at that observation and,
  with SGCA, its attention maps (one [Nq, Mkv] matrix per layer).

A decision is only ever made at an unvisited node (visited nodes are masked), so the graph map's
per-viewpoint STOP probabilities are per step. :func:`custom_episode` builds the episode of a custom
instruction (no goal); :func:`format_trace` gives the CLI's lines.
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
from .policy import load_policy_agent
from .rollout import rollout

EMPTY = "(empty)"  # shown for a brain text that generated nothing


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
    agent, root: DatasetRoot, episode: Episode, texts: bool = True, max_steps: int | None = None
) -> Trace:
    """Run ``agent`` (a :class:`~textdreamer.agents.policy.PolicyAgent`) greedily on ``episode`` and record
    every decision; ``texts``: also generate the brains' texts (one batched ``generate`` per brain)."""
    cfg = agent.cfg
    steps_cap = max_steps or cfg.max_steps
    if steps_cap < 1:
        raise ConfigError(f"explain: --max-steps must be >= 1, got {steps_cap}")
    rec = _Recorder(agent.brains)
    attentions: list[list[np.ndarray]] = []
    inj = agent.model.injection
    hook = None
    if inj is not None and has_sgca(cfg):
        inj.record = True
        hook = inj.register_forward_hook(
            lambda m, _i, _o: attentions.append([a[0].float().cpu().numpy() for a in m.last_attentions])
        )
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
    graph = root.graph(episode.scan)
    steps = []
    for t, o in enumerate(obs):
        nxt = vps[t + 1] if t + 1 < len(vps) else None
        steps.append(
            ExplainStep(
                t=t,
                viewpoint=o.viewpoint,
                heading=o.heading,
                choice=nxt,
                hops=at[t + 1] - at[t] if nxt is not None else 0,
                path_index=at[t],
                stop_prob=gm.stop_probs[o.viewpoint],
                candidates=candidates(graph, o.viewpoint, snap_heading(o.heading)),
                state=generated["state"][t] if "state" in generated else None,
                imagination=generated["imagination"][t] if "imagination" in generated else None,
                attentions=attentions[t] if attentions else None,
            )
        )
    return Trace(episode, steps, traj, gm, cfg.brains, observations=obs)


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
        if s.choice is None:
            what = "STOP"
        else:
            what = f"-> {s.choice}" + (f" ({s.hops} hops)" if s.hops > 1 else "")
        lines.append(
            f"step {s.t}: at {s.viewpoint} (heading {math.degrees(s.heading):.0f} deg): {what}   "
            f"P(STOP)={s.stop_prob:.3f}"
        )
        if trace.brains != "none":
            cands = ", ".join(f"{w}: {vp}" for vp, w in s.candidates) or "none"
            lines.append(f"  candidates: {cands}")
            if s.state is not None:
                lines.append(f"  state: {s.state or EMPTY}")
            if s.imagination is not None:
                lines.append(f"  imagination: {s.imagination or EMPTY}")
    moved = trace.end != (trace.steps[-1].viewpoint if trace.steps else ep.start)
    lines.append(
        f"end: {trace.end} after {len(trace.steps)} decisions"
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
