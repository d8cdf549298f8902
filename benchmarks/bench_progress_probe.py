"""Does the policy already know where it is in the instruction? (issue 13: why the state brain adds nothing)

A linear probe (brains.quality.fit_probe, the one ``brain eval --probe`` uses) of the now clause's position
(5 classes) fit on the decisions a trained policy makes on the ground-truth path of train episodes and
scored on those of a held-out split, from (a) the policy's own final graph-token states at that decision
(the STOP token's and the current node's, [2 H]), (b) a state brain's E_t at the same (episode, step)
(brains.quality.probe_features), (c) both. Greedy decoding; a decision counts while the agent's path is
still the ground truth's prefix. Prints and writes JSON.

    python benchmarks/bench_progress_probe.py --run RUN --brain BRAIN --root ROOT [--dataset SYN]
        [--train-episodes 400] [--split val_seen] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from textdreamer.agents.explain import trace_episode
from textdreamer.agents.policy import load_policy_agent
from textdreamer.brains.inputs import Observer
from textdreamer.brains.labels import labels_path, read_labels
from textdreamer.brains.quality import (
    PROBE_CLASSES,
    fit_probe,
    now_clauses,
    now_positions,
    paired_bootstrap,
    probe_features,
)
from textdreamer.brains.trained import load_brain
from textdreamer.data.features import FeatureFile
from textdreamer.data.root import DatasetRoot


def policy_states(agent, root: DatasetRoot, episodes, records: dict) -> tuple[list[dict], torch.Tensor]:
    """(label records, [N, 2 H] policy states) of the on-path decisions of ``episodes`` that have a record."""
    model, captured = agent.model, []
    navigate = model.navigate

    def recording(text, node_img, graph, *args, **kwargs):
        out = navigate(text, node_img, graph, *args, **kwargs)
        captured.append((out, graph.vpids[0]))
        return out

    model.navigate = recording
    recs, feats = [], []
    try:
        for ep in episodes:
            captured.clear()
            trace = trace_episode(agent, root, ep, texts=False)
            if len(captured) != len(trace.steps):
                raise RuntimeError(f"{ep.instr_id}: {len(captured)} navigate calls for {len(trace.steps)} decisions")
            for s, (out, vpids) in zip(trace.steps, captured):
                rec = records.get((ep.instr_id, s.path_index))
                if not s.on_path or rec is None:
                    continue
                st = out.states[0].float()  # [S, H]: STOP, then the graph's nodes (vpids)
                recs.append(rec)
                feats.append(torch.cat([st[0], st[vpids.index(s.viewpoint)]]))
    finally:
        model.navigate = navigate
    return recs, torch.stack(feats)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True)
    p.add_argument("--brain", required=True, help="a state brain directory")
    p.add_argument("--root", required=True)
    p.add_argument("--dataset", default="SYN")
    p.add_argument("--train-episodes", type=int, default=400)
    p.add_argument("--split", default="val_seen")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    torch.manual_seed(0)
    root = DatasetRoot(args.root)
    agent = load_policy_agent(args.run, root)
    brain, meta = load_brain(args.brain)
    obs = Observer(root, FeatureFile(meta["features"]))
    out = {"run_dir": args.run, "brain_dir": args.brain, "split": args.split, "classes": PROBE_CLASSES}
    data = {}
    for split, n in (("train", args.train_episodes), (args.split, None)):
        labels = read_labels(labels_path(root, "state", split), args.dataset)
        by_key = {(r["instr_id"], int(r["step"])): r for r in labels}
        eps = [e for e in root.episodes(args.dataset, split) if (e.instr_id, 0) in by_key]
        eps = [eps[i] for i in sorted(np.random.default_rng(0).permutation(len(eps))[:n])] if n else eps
        recs, pol = policy_states(agent, root, eps, by_key)
        y = now_positions(recs, now_clauses(labels))
        data[split] = (pol, probe_features(brain, obs, recs), y)
        out[f"{split}_decisions"] = len(recs)
    (p_fit, b_fit, y_fit), (p_ev, b_ev, y) = data["train"], data[args.split]
    hits = {}
    for name, (x_fit, x_ev) in {
        "policy": (p_fit, p_ev),
        "brain": (b_fit, b_ev),
        "policy+brain": (torch.cat([p_fit, b_fit], 1), torch.cat([p_ev, b_ev], 1)),
    }.items():
        predict = fit_probe(x_fit, y_fit, PROBE_CLASSES)
        hits[name] = (predict(x_ev) == y).float().tolist()
        out[name] = round(float(np.mean(hits[name])), 4)
    out["majority"] = round(float((y == torch.bincount(y_fit, minlength=PROBE_CLASSES).argmax()).float().mean()), 4)
    out["brain_vs_policy"] = paired_bootstrap(hits["brain"], hits["policy"])
    out["policy+brain_vs_policy"] = paired_bootstrap(hits["policy+brain"], hits["policy"])
    agent.brains and agent.brains.close()
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
