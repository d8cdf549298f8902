"""Subcommands of the brains: ``lm pretrain``, ``labels collect``, ``brain train|explain|eval|cache``."""

from __future__ import annotations

import json

from ..brains.directions import candidates, move_heading, snap_heading
from ..brains.labels import collect_labels, default_splits, episode_labels
from ..config import load_config
from ..data.features import FeatureFile
from ..data.root import DatasetRoot
from ..errors import ConfigError, DataError


def _overrides(p) -> None:
    p.add_argument("--config", default="cpu", help="preset (tiny, cpu, paper) or a YAML file")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. brain.lr=1e-4")


def _config(args):
    for ov in args.overrides:
        if "=" not in ov:
            raise ConfigError(f"unexpected argument {ov!r}: overrides are key=value")
    return load_config(args.config, args.overrides)


def register(sub) -> None:
    """Add this area's subcommands to the top-level subparsers."""
    lm = sub.add_parser("lm", help="the embedded language model", description="The embedded T5 backbone.")
    lsub = lm.add_subparsers(dest="lm_command", required=True)
    p = lsub.add_parser(
        "pretrain",
        help="train a tokenizer and a small T5 (span corruption) on train-split text",
        description="Train a BPE tokenizer and a small T5 with span corruption on the train "
        "split's instructions and train-scan captions; save both with save_pretrained. With "
        "lm.encoder=minilm the encoder is the packaged pretrained MiniLM-L6 (frozen, its WordPiece "
        "tokenizer) and only a T5 decoder is trained.",
    )
    p.add_argument("--root", required=True, help="dataset root folder")
    p.add_argument("--dataset", default="SYN", help="annotation set whose train split gives the text")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    _overrides(p)
    p.set_defaults(func=run_pretrain)

    lab = sub.add_parser("labels", help="brain training targets", description="Brain training targets.")
    labsub = lab.add_subparsers(dest="labels_command", required=True)
    c = labsub.add_parser(
        "collect",
        help="write state or imagination labels along the ground-truth paths",
        description="Write ROOT labels/{brain}_{split}.jsonl, one record per (instr_id, step); "
        "resumable (existing records are kept and skipped).",
    )
    c.add_argument("--root", required=True, help="dataset root folder")
    c.add_argument("--dataset", default="SYN", help="annotation set")
    c.add_argument("--brain", required=True, choices=("state", "imagination"), help="which brain's targets")
    c.add_argument(
        "--teacher",
        choices=("oracle", "aligner", "api", "captions"),
        default=None,
        help="state: oracle (SYN alignment, default for SYN), aligner (default otherwise) or api; "
        "imagination: captions",
    )
    c.add_argument("--split", nargs="+", default=None, help="splits (default: all with paths)")
    c.add_argument(
        "--off-path",
        type=int,
        default=0,
        metavar="K",
        help="also label every viewpoint within K hops of each path (state: the nearest path step's label, "
        "as the oracle serves it off the path)",
    )
    c.add_argument("--api-base-url", default="https://api.openai.com/v1", help="OpenAI-compatible API base URL")
    c.add_argument("--api-model", default="gpt-4o-mini", help="teacher model name")
    c.add_argument("--api-key-env", default="OPENAI_API_KEY", help="environment variable holding the API key")
    c.add_argument("--api-workers", type=int, default=4, help="concurrent API requests")
    c.add_argument("--api-cache", default=None, help="answer cache folder (default: LABELS_DIR/api_cache)")
    c.set_defaults(func=run_labels)

    b = sub.add_parser(
        "brain", help="the two brains (Q-Former + frozen T5)", description="State and imagination brains."
    )
    bsub = b.add_subparsers(dest="brain_command", required=True)
    t = bsub.add_parser(
        "train",
        help="stage 1: train a brain's Q-Former on its labels",
        description="Train query tokens, Q-Former and projections of a brain; the LM stays frozen.",
    )
    t.add_argument("--brain", required=True, choices=("state", "imagination"), help="which brain")
    t.add_argument("--root", required=True, help="dataset root folder")
    t.add_argument("--dataset", default="SYN", help="annotation set of the labels")
    t.add_argument(
        "--lm",
        required=True,
        help="LM: a packaged LLM by name (smollm2, gemma3-270m) or a checkpoint directory (Flan-T5, "
        "InstructBLIP, any causal LM such as LLaMA / Vicuna / SmolLM / Gemma, or lm pretrain's)",
    )
    t.add_argument("--features", default=None, help="feature file name under ROOT/features (default: the only one)")
    t.add_argument("--out", required=True, help="brain checkpoint directory")
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    _overrides(t)
    t.set_defaults(func=run_train)
    e = bsub.add_parser(
        "explain",
        help="print a brain's generated text next to its label",
        description="Generate the state or imagination text at one step of one episode.",
    )
    e.add_argument("--brain", required=True, help="trained brain directory (brain train --out)")
    e.add_argument("--root", required=True, help="dataset root folder")
    e.add_argument("--dataset", default="SYN", help="annotation set")
    e.add_argument("--instr-id", required=True, help="instruction id, e.g. 12_0")
    e.add_argument("--step", type=int, default=0, help="step along the ground-truth path")
    e.add_argument("--features", default=None, help="feature file (default: the one the brain was trained on)")
    e.set_defaults(func=run_explain)
    q = bsub.add_parser(
        "eval",
        help="score a brain's generated texts per target kind (vs a blind twin, vs most-frequent)",
        description="Generate a brain's texts for a seeded sample of a labels split and score the words that "
        "carry information: the state's current sub-instruction and next landmark, the imagination's room "
        "per direction; --against brains (e.g. the blind twin) are scored on the same items, with paired "
        "bootstrap intervals.",
    )
    q.add_argument("--brain", required=True, help="trained brain directory (brain train --out)")
    q.add_argument("--against", nargs="*", default=[], help="brains of the same kind scored on the same items")
    q.add_argument("--root", required=True, help="dataset root folder")
    q.add_argument("--dataset", default="SYN", help="annotation set of the labels")
    q.add_argument("--split", default="val_unseen", help="labels split")
    q.add_argument("--max-records", type=int, default=256, help="label records scored (a fixed, seeded sample)")
    q.add_argument("--seed", type=int, default=0, help="seed of the sample and the bootstrap")
    q.add_argument("--features", default=None, help="feature file (default: the one the brain was trained on)")
    q.add_argument(
        "--no-repeat-ngram", type=int, default=0, help="greedy decoding: n-grams that never repeat (default 0: off)"
    )
    q.add_argument(
        "--repetition-penalty",
        type=float,
        default=1.0,
        help="greedy decoding: penalty of generated tokens (default 1: off)",
    )
    q.add_argument(
        "--max-new-tokens",
        type=int,
        default=0,
        help="greedy decoding: tokens written per text (0: each brain's brain.max_new_tokens, else its max_target_tokens)",
    )
    q.add_argument(
        "--probe",
        type=int,
        default=0,
        help="state brains: fit a linear probe of the current sub-instruction's position on the E_t of this "
        "many train records (0: off)",
    )
    q.add_argument(
        "--rank",
        action="store_true",
        help="also score each brain's most likely text among the labels of the record's instruction (no decoding)",
    )
    q.add_argument("--out", default=None, help="also write the report (JSON) here")
    q.set_defaults(func=run_eval)
    k = bsub.add_parser(
        "cache",
        help="fill a brain's embedding cache ahead of policy training",
        description="Encode, for each episode, every viewpoint within --hops of its path at every "
        "heading an agent can arrive with, into an HDF5 embedding cache (one writer).",
    )
    k.add_argument("--brain", required=True, help="trained brain directory (brain train --out)")
    k.add_argument("--root", required=True, help="dataset root folder")
    k.add_argument("--dataset", default="SYN", help="annotation set")
    k.add_argument("--split", nargs="+", default=None, help="splits (default: all)")
    k.add_argument("--hops", type=int, default=1, help="viewpoints within this many hops of each path")
    k.add_argument(
        "--path-headings",
        action="store_true",
        help="only each path's own (viewpoint, heading) pairs, as a teacher-forced rollout meets them "
        "(the rest is encoded on demand during training)",
    )
    k.add_argument("--out", required=True, help="HDF5 cache file (shared by brains: keys carry the brain digest)")
    k.add_argument("--features", default=None, help="feature file (default: the one the brain was trained on)")
    k.add_argument(
        "--repack", action="store_true", help="first move the brain's per-key entries (earlier versions) into parts"
    )
    k.add_argument(
        "--pool",
        type=int,
        default=0,
        help="store each state mean-pooled into P segments, as a policy with policy.brain_tokens=P reads it "
        "(~7x smaller at 16; default 0: unpooled, which serves every policy)",
    )
    k.set_defaults(func=run_cache)


def run_pretrain(args) -> int:
    from ..train.lm_trainer import pretrain_lm

    cfg = _config(args)
    m = pretrain_lm(DatasetRoot(args.root), args.dataset, cfg.lm, args.out, resume=args.resume)
    print(json.dumps({k: m[k] for k in ("heldout_loss", "unigram_baseline", "steps", "train_texts", "wall_s")}))
    return 0


def run_labels(args) -> int:
    root = DatasetRoot(args.root)
    api = None
    if args.teacher == "api":
        api = {
            "base_url": args.api_base_url,
            "model": args.api_model,
            "api_key_env": args.api_key_env,
            "cache_dir": args.api_cache or str(root.labels_dir() / "api_cache"),
            "workers": args.api_workers,
        }
    splits = args.split or default_splits(root, args.dataset)
    summary = collect_labels(
        root, args.dataset, args.brain, splits, args.teacher, api_options=api, off_path=args.off_path
    )
    print(json.dumps(summary))
    return 0


def run_train(args) -> int:
    from ..train.brain_trainer import train_brain

    cfg = _config(args)
    meta = train_brain(
        args.brain,
        DatasetRoot(args.root),
        args.dataset,
        args.lm,
        cfg.brain,
        args.out,
        features=args.features,
        resume=args.resume,
    )
    print(json.dumps({"out": args.out, "step": meta["step"], "best": meta["best"]}))
    return 0


def run_eval(args) -> int:
    from ..brains.quality import evaluate_brains
    from ..data.jsonio import write_json_atomic

    if args.max_records < 1:
        raise ConfigError(f"--max-records must be >= 1, got {args.max_records}")
    if args.no_repeat_ngram < 0 or args.repetition_penalty <= 0 or args.max_new_tokens < 0:
        raise ConfigError("--no-repeat-ngram and --max-new-tokens must be >= 0 and --repetition-penalty > 0")
    report = evaluate_brains(
        [args.brain, *args.against],
        DatasetRoot(args.root),
        args.dataset,
        args.split,
        args.max_records,
        args.seed,
        features=args.features,
        progress=True,
        no_repeat_ngram=args.no_repeat_ngram,
        repetition_penalty=args.repetition_penalty,
        probe=args.probe,
        max_new_tokens=args.max_new_tokens,
        rank=args.rank,
    )
    if args.out:
        write_json_atomic(args.out, report)
    print(json.dumps(report, indent=1))
    return 0


def run_cache(args) -> int:
    from ..brains.cache import brain_cache_writer

    root = DatasetRoot(args.root)
    splits = args.split or root.datasets().get(args.dataset, [])
    pool = args.pool
    if pool < 0:
        raise ConfigError(f"--pool must be >= 0, got {pool}")
    features = args.features and root.feature_file(args.features)
    with brain_cache_writer(args.brain, root, pool=pool, path=args.out, features=features) as cache:
        moved = cache.repack() if args.repack else 0
        n = sum(
            cache.fill(root.episodes(args.dataset, s), k_hops=args.hops, path_headings=args.path_headings)
            for s in splits
        )
        print(
            json.dumps(
                {
                    "out": args.out,
                    "brain": cache.brain.digest,
                    "pool": pool,
                    "repacked": moved,
                    "computed": n,
                    "entries": len(cache),
                }
            )
        )
    return 0


def run_explain(args) -> int:
    import textwrap

    from ..agents.describe import EMPTY, Describer
    from ..brains.inputs import Observer, Sample
    from ..brains.trained import load_brain

    root = DatasetRoot(args.root)
    brain, meta = load_brain(args.brain)
    ep = next(
        (
            e
            for s in root.datasets().get(args.dataset, [])
            for e in root.episodes(args.dataset, s)
            if e.instr_id == args.instr_id
        ),
        None,
    )
    if ep is None:
        raise DataError(root.path / "annotations", args.instr_id, f"no {args.dataset} episode with this instr_id")
    if not 0 <= args.step < len(ep.path):
        raise DataError(
            root.path / "annotations", f"{args.instr_id}.step", f"step {args.step} outside 0..{len(ep.path) - 1}"
        )
    vp = ep.path[args.step]
    graph = root.graph(ep.scan)
    heading = move_heading(graph, ep.path, args.step, ep.heading)
    feats = FeatureFile(args.features and root.feature_file(args.features) or meta["features"])
    obs = Observer.for_brain(root, feats, brain.cfg)
    text = brain.generate(obs.batch([Sample(ep.instruction, ep.scan, vp, heading)]))[0]
    describe, cands = Describer(root), candidates(graph, vp, snap_heading(heading))
    label = episode_labels(root, args.dataset, meta["kind"], ep.instr_id).get(args.step)
    if label is None and meta["kind"] == "imagination":  # the candidates' captions, as labels collect makes them
        label = describe.imagination_label(ep.scan, cands)
    came_from = ep.path[args.step - 1] if args.step else None
    print(f"instruction: {ep.instruction}")
    print(
        f"step {args.step} at {describe.name(ep.scan, vp, came_from, heading)}, viewpoint {vp} "
        f"(heading {heading:.2f} rad)"
    )
    rows = (
        ("candidates", ", ".join(describe.candidates(ep.scan, vp, cands)) or "none"),
        (f"{meta['kind']} brain", text or EMPTY),
        ("label", label if label is not None else "(not collected)"),
    )
    for what, line in rows:
        print(textwrap.fill(line, width=100, initial_indent=f"{what + ':':<19}", subsequent_indent=" " * 19))
    return 0
