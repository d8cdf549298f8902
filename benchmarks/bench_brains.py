"""Benchmark of stage 1 (the two brains) on SYN with the cpu presets, on the 2 CPU cores.

Stages (each skipped when its output exists in the work dir, so a rerun only redoes what is missing):
world (SYN ``--config cpu``) -> ``data featurize --source captions`` -> ``labels collect`` (state:
oracle; imagination: captions) -> ``lm pretrain --config cpu`` (its corpus holds the train labels' texts)
-> ``brain train`` of both brains and of their blind twins (``brain.zero_visual=true``: the Q-Former's visual input zeroed).

Reported per brain, on the val_unseen labels (the same seeded subset the trainer validates on):
- val loss and teacher-forced token accuracy of the brain and of its blind twin;
- the most-frequent-caption baseline: the most frequent train target predicted for every record
  (token accuracy = share of target positions whose token equals the constant's token there);
- brain - blind twin on the same records: loss and token-accuracy differences with a paired bootstrap
  95% interval over records (``paired_vs_blind``; token accuracy in points);
- generation: exact-match rate and mean token F1 of greedy text on 64 val records;
plus wall time and steps per second of training, the LM's held-out loss vs its unigram baseline, the
aligner's step accuracy on SYN val_unseen, and encode() throughput (prompts/s) without the cache,
filling the cache, and from the cache (hits).

Run: ``.venv/bin/python -m benchmarks.bench_brains [--work DIR] [--threads N] [--lm-steps N] [--brain-steps N] [--jobs 2]
[--brains state imagination] [--out FILE] [brain.key=value ...]`` -> benchmarks/results/brains.json (``--brains``: only these brains
and their twins are trained and reported; a work dir may reuse another's world and LM through symlinks)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections import Counter
from pathlib import Path

OUT = Path(__file__).parent / "results" / "brains.json"
BRAINS = ("state", "imagination")


def _cli(*argv: str) -> float:
    from textdreamer.cli import main

    t0 = time.perf_counter()
    rc = main(list(argv))
    if rc != 0:
        raise SystemExit(f"textdreamer {' '.join(argv)} failed with exit {rc}")
    return round(time.perf_counter() - t0, 1)


def _token_f1(a: str, b: str) -> float:
    ca, cb = Counter(a.split()), Counter(b.split())
    common = sum((ca & cb).values())
    if not common:
        return 0.0
    p, r = common / sum(ca.values()), common / sum(cb.values())
    return 2 * p * r / (p + r)


def most_frequent_baseline(brain, train_targets: list[str], val_targets: list[str]) -> dict:
    """Token accuracy of predicting the most frequent train target for every val record."""
    const = Counter(train_targets).most_common(1)[0][0]
    ids = brain._target_ids([const])[0].tolist()
    correct = n = 0
    for row in brain._target_ids(val_targets).tolist():
        row = [t for t in row if t != -100]
        correct += sum(1 for i, t in enumerate(row) if i < len(ids) and ids[i] == t)
        n += len(row)
    return {
        "text": const,
        "val_token_acc": round(correct / n, 5),
        "exact_match": round(sum(t == const for t in val_targets) / len(val_targets), 5),
    }


def evaluate_brain(brain_dir: Path, root, labels_file: Path, n_gen: int = 64) -> dict:
    import numpy as np
    import torch

    from textdreamer.brains.inputs import Observer
    from textdreamer.brains.labels import read_labels
    from textdreamer.brains.trained import load_brain
    from textdreamer.data.features import FeatureFile
    from textdreamer.train.brain_trainer import _samples, validate

    brain, meta = load_brain(brain_dir)
    obs = Observer(root, FeatureFile(meta["features"]))
    recs = read_labels(labels_file, "SYN")
    cfg = brain.cfg
    val = [
        _samples(recs)[i] for i in sorted(np.random.default_rng(cfg.seed).permutation(len(recs))[: cfg.max_val_records])
    ]
    v = validate(brain, obs, val, cfg.batch_size) | token_accuracy_by_kind(brain, obs, val, cfg.batch_size)
    gen = val[:n_gen]
    texts = []
    with torch.no_grad():
        for i in range(0, len(gen), 16):
            texts += brain.generate(obs.batch(gen[i : i + 16]))
    v["gen_exact_match"] = round(float(np.mean([t == s.target for t, s in zip(texts, gen)])), 4)
    v["gen_token_f1"] = round(float(np.mean([_token_f1(t, s.target) for t, s in zip(texts, gen)])), 4)
    v["examples"] = [{"target": s.target, "generated": t} for s, t in list(zip(gen, texts))[:3]]
    return v, brain, obs, val


FUNCTION_WORDS = {":", ";", ",", ".", "a", "an", "the", "with", "and", "of", "</s>", ""}


def token_accuracy_by_kind(brain, obs, samples: list, batch_size: int = 16) -> dict:
    """Teacher-forced token accuracy split into *structure* tokens (the direction words the prompt
    lists, punctuation, articles, "with"/"and": what the instruction and the prompt already give away)
    and *content* tokens (rooms, objects, attributes: what only the observation can tell)."""
    import torch

    from textdreamer.brains.directions import DIRECTIONS

    structure_words = FUNCTION_WORDS | set(DIRECTIONS)
    tok = brain.tokenizer
    hits = {"structure": [0, 0], "content": [0, 0]}
    per_record = []  # (summed target-token CE, correct tokens, target tokens) per sample, for paired_vs_blind
    with torch.no_grad():
        for i in range(0, len(samples), batch_size):
            inp = obs.batch(samples[i : i + batch_size])
            embeds, mask = brain.lm_inputs(inp)
            labels = brain._target_ids(inp.targets)
            logits = brain.lm(inputs_embeds=embeds, attention_mask=mask, labels=labels).logits
            pred = logits.argmax(-1)
            ce = torch.nn.functional.cross_entropy(logits.transpose(1, 2), labels, ignore_index=-100, reduction="none")
            valid = labels != -100
            per_record += [
                (float(c[v].sum()), int((p_[v] == l_[v]).sum()), int(v.sum()))
                for c, v, p_, l_ in zip(ce, valid, pred, labels)
            ]
            for row_l, row_p in zip(labels.tolist(), pred.tolist()):
                for t, p in zip(row_l, row_p):
                    if t == -100:
                        continue
                    piece = tok.convert_ids_to_tokens(t).replace("\u2581", "").lower()
                    kind = "structure" if piece in structure_words else "content"
                    hits[kind][0] += int(t == p)
                    hits[kind][1] += 1
    return (
        {f"{k}_token_acc": round(c / max(n, 1), 5) for k, (c, n) in hits.items()}
        | {f"{k}_tokens": n for k, (c, n) in hits.items()}
        | {"per_record": per_record}
    )


def paired_vs_blind(brain_recs: list, blind_recs: list, resamples: int = 2000, seed: int = 0) -> dict:
    """Brain - blind twin on the same val records: token-level loss and accuracy differences with a
    paired bootstrap over records (95% percentile interval). Records are (CE sum, correct, tokens)."""
    import numpy as np

    a, b = np.asarray(brain_recs, float), np.asarray(blind_recs, float)
    if a.shape != b.shape or not np.array_equal(a[:, 2], b[:, 2]):
        raise ValueError("brain and blind twin were not scored on the same records")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), size=(resamples, len(a)))

    def stat(x, col):  # token-weighted mean over the resampled records
        return x[idx, col].sum(1) / x[idx, 2].sum(1)

    out = {"records": len(a), "resamples": resamples}
    for name, col, scale in (("loss", 0, 1.0), ("token_acc", 1, 100.0)):
        diff = (a[:, col].sum() - b[:, col].sum()) / a[:, 2].sum() * scale
        boot = (stat(a, col) - stat(b, col)) * scale
        lo, hi = np.percentile(boot, [2.5, 97.5])
        out[f"{name}_diff"] = {
            "value": round(float(diff), 4),
            "ci95": [round(float(lo), 4), round(float(hi), 4)],
            "excludes_zero": bool(lo > 0 or hi < 0),
        }
    return out


def encode_throughput(brain, obs, root, work: Path, n_episodes: int = 40) -> dict:
    import torch

    from textdreamer.brains.cache import EmbeddingCache, Query
    from textdreamer.brains.directions import move_heading

    eps = root.episodes("SYN", "val_unseen")[:n_episodes]
    qs = []
    for ep in eps:
        g = root.graph(ep.scan)
        qs += [
            Query(ep.instr_id, ep.instruction, ep.scan, vp, move_heading(g, ep.path, t, ep.heading))
            for t, vp in enumerate(ep.path)
        ]
    bs = 32
    from textdreamer.brains.inputs import Sample

    t0 = time.perf_counter()
    with torch.no_grad():
        for i in range(0, len(qs), bs):
            brain.encode(obs.batch([Sample(q.instruction, q.scan, q.viewpoint, q.heading) for q in qs[i : i + bs]]))
    direct = len(qs) / (time.perf_counter() - t0)
    path = work / "cache" / f"{brain.kind}.h5"
    if path.exists():
        path.unlink()
    with EmbeddingCache(path, brain, obs, mode="a", batch_size=bs) as cache:
        t0 = time.perf_counter()
        for i in range(0, len(qs), bs):
            cache.get_batch(qs[i : i + bs])
        fill = len(qs) / (time.perf_counter() - t0)
    with EmbeddingCache(path, brain, obs, mode="r") as reader:
        t0 = time.perf_counter()
        for i in range(0, len(qs), bs):
            reader.get_batch(qs[i : i + bs])
        hit_cold = len(qs) / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for i in range(0, len(qs), bs):
            reader.get_batch(qs[i : i + bs])
        hit_warm = len(qs) / (time.perf_counter() - t0)
        counts = {"hits": reader.hits, "misses": reader.misses}
    return {
        "prompts": len(qs),
        "batch_size": bs,
        "encode_prompts_per_s": round(direct, 1),
        "cache_fill_prompts_per_s": round(fill, 1),
        "cache_hit_file_prompts_per_s": round(hit_cold, 1),
        "cache_hit_memory_prompts_per_s": round(hit_warm, 1),
        "reader_counts": counts,
        "file_mib": round(path.stat().st_size / 2**20, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="benchmarks/work/brains", help="work folder (world, LM, brains)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--brain-steps", type=int, default=0, help="brain.steps of every brain (0: the cpu preset's)")
    ap.add_argument("--lm-steps", type=int, default=0, help="lm.steps of the LM pretrain (0: the cpu preset's)")
    ap.add_argument("--jobs", type=int, default=2, help="brain trainings run side by side")
    ap.add_argument("--brains", nargs="+", choices=BRAINS, default=list(BRAINS), help="brains to train and report")
    ap.add_argument("--out", default=str(OUT), help="result JSON")
    ap.add_argument("overrides", nargs="*", metavar="brain.key=value", help="config overrides of every brain trained")
    args = ap.parse_args()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from textdreamer.brains.aligner import evaluate as evaluate_aligner
    from textdreamer.brains.labels import labels_path, read_labels
    from textdreamer.data.root import DatasetRoot

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    root_dir, lm_dir = work / "syn", work / "lm"
    times = {}
    load = {"start": os.getloadavg()}
    if not (root_dir / "annotations").is_dir():
        times["world"] = _cli("world", "generate", "--out", str(root_dir), "--config", "cpu")
    if not (root_dir / "features" / "captions.hdf5").is_file():
        times["featurize"] = _cli("data", "featurize", "--root", str(root_dir), "--source", "captions")
    root = DatasetRoot(root_dir)  # labels first: the LM's corpus holds their train texts (lm.corpus_labels)
    for b in BRAINS:
        if not labels_path(root, b, "val_unseen").is_file():
            times[f"labels_{b}"] = _cli("labels", "collect", "--root", str(root_dir), "--dataset", "SYN", "--brain", b)
    if not (lm_dir / "pretrain_metrics.json").is_file():
        times["lm_pretrain"] = _cli(
            "lm",
            "pretrain",
            "--root",
            str(root_dir),
            "--dataset",
            "SYN",
            "--config",
            "cpu",
            "--out",
            str(lm_dir),
            *([f"lm.steps={args.lm_steps}"] if args.lm_steps else []),
        )
    results = {}
    steps = [f"brain.steps={args.brain_steps}"] if args.brain_steps else []
    jobs = {}
    for b in args.brains:
        for variant, extra in (("brain", []), ("blind", ["brain.zero_visual=true"])):
            out = work / f"{b}_{variant}"
            if not (out / "state.json").is_file() or json.loads((out / "state.json").read_text())["step"] < 1:
                jobs[f"train_{b}_{variant}"] = [
                    [
                        "brain",
                        "train",
                        "--brain",
                        b,
                        "--root",
                        str(root_dir),
                        "--dataset",
                        "SYN",
                        "--lm",
                        str(lm_dir),
                        "--config",
                        "cpu",
                        "--out",
                        str(out),
                        *steps,
                        *args.overrides,
                        *extra,
                    ]
                ]
    if jobs:  # side by side, one thread each (logs under WORK/logs)
        from textdreamer.cli import main as cli_main
        from textdreamer.pipeline import run_jobs

        t0 = time.perf_counter()
        run_jobs(
            {name: [(cli_main, {"argv": argv}) for argv in argvs] for name, argvs in jobs.items()},
            work / "logs",
            args.jobs,
        )
        times["train_brains_side_by_side"] = round(time.perf_counter() - t0, 1)
    for b in args.brains:
        st = json.loads((work / f"{b}_brain" / "state.json").read_text())
        v, brain, obs, _ = evaluate_brain(work / f"{b}_brain", root, labels_path(root, b, "val_unseen"))
        blind, *_ = evaluate_brain(work / f"{b}_blind", root, labels_path(root, b, "val_unseen"))
        train_t = [r["target"] for r in read_labels(labels_path(root, b, "train"), "SYN")]
        val_t = [r["target"] for r in read_labels(labels_path(root, b, "val_unseen"), "SYN")]
        results[b] = {
            "brain": v,
            "blind": blind,
            "most_frequent": most_frequent_baseline(brain, train_t, val_t),
            "train_wall_s": st["wall_s"],
            "steps": st["step"],
            "steps_per_s": round(st["step"] / st["wall_s"], 3),
            "train_records": st["train_records"],
            "trainable_params": sum(p.numel() for p in brain.parameters() if p.requires_grad),
            "encode": encode_throughput(brain, obs, root, work),
        }
        results[b]["paired_vs_blind"] = paired_vs_blind(v.pop("per_record"), blind.pop("per_record"))
        results[b]["beats_blind"] = v["val_loss"] < blind["val_loss"] and v["val_token_acc"] > blind["val_token_acc"]
        results[b]["beats_most_frequent"] = v["val_token_acc"] > results[b]["most_frequent"]["val_token_acc"]
    lm = json.loads((lm_dir / "pretrain_metrics.json").read_text())
    report = {
        "benchmark": "stage-1 brains on SYN (cpu presets)",
        "brain_steps": args.brain_steps or "cpu preset",
        "overrides": args.overrides,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "torch_threads": torch.get_num_threads()},
        "load_avg": {**load, "end": os.getloadavg()},
        "stage_wall_s_this_run": times,
        "lm": {k: lm[k] for k in ("heldout_loss", "unigram_baseline", "steps", "train_texts", "parameters", "wall_s")},
        "aligner_syn_val_unseen": evaluate_aligner(root, "SYN", "val_unseen"),
        "brains": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
