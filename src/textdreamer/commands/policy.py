"""``textdreamer policy train``: stage-2 training of the graph policy (BC + PID)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from ..config import load_config
from ..errors import ConfigError


def register(sub) -> None:
    """Add ``policy train`` to the top-level subparsers."""
    p = sub.add_parser(
        "policy", help="graph navigation policy", description="Graph navigation policy (DUET-style, GASA)."
    )
    psub = p.add_subparsers(dest="policy_command", required=True)
    t = psub.add_parser(
        "train",
        help="train the policy with lambda * BC + PID",
        description="Train the graph policy: teacher-forced BC + sampled PID rollouts, "
        "greedy validation with the reference scorer, best checkpoint by the SPL of train.best_split (val_seen).",
    )
    t.add_argument("--root", required=True, help="dataset root folder")
    t.add_argument("--dataset", default="SYN", help="annotation set (SYN, R2R, ...)")
    t.add_argument("--features", default=None, help="feature file name under ROOT/features (default: the only one)")
    t.add_argument("--config", default="cpu", help="preset (tiny, cpu, paper) or a YAML file")
    t.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, e.g. train.iterations=500")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    t.add_argument("--quiet", action="store_true", help="no progress bars")
    t.set_defaults(func=run_train)
    e = psub.add_parser(
        "export",
        help="a run's best checkpoint as a model directory (models/NAME)",
        description="Copy the best checkpoint of a run (weights and meta, no optimizer state), its "
        "run.json and metrics.jsonl into a directory that `textdreamer eval --agent DIR` "
        "and `textdreamer explain --run DIR` load. An ATD run is written by save_pretrained: its "
        "brains' weights and LM inside the directory (--cache: their embedding caches too).",
    )
    e.add_argument("--run", required=True, help="policy run directory (policy train --out)")
    e.add_argument("--out", required=True, help="model directory to write (must not exist)")
    e.add_argument("--root", default=None, help="ATD runs: the dataset root whose features the run trained on")
    e.add_argument("--cache", action="store_true", help="ATD runs: copy the brains' embedding caches too")
    e.set_defaults(func=run_export)


def run_train(args) -> int:
    from ..train import distributed
    from ..train.policy_trainer import PolicyTrainer

    for ov in args.overrides:
        if "=" not in ov:
            raise ConfigError(f"unexpected argument {ov!r}: overrides are key=value")
    cfg = load_config(args.config, args.overrides)
    try:  # under torchrun the trainer joins the process group (see textdreamer.train.distributed)
        trainer = PolicyTrainer(cfg, args.root, args.dataset, args.out, features=args.features, progress=not args.quiet)
        res = trainer.run(resume=args.resume)
    finally:
        distributed.cleanup()
    if trainer.rank == 0:  # one summary line, from rank 0
        print(
            json.dumps(
                {
                    "out": str(args.out),
                    "iteration": res["iteration"],
                    "best": res["best"],
                    "val": {k: {m: round(v[m], 2) for m in ("SR", "SPL", "NE")} for k, v in res["last_val"].items()},
                }
            )
        )
    return 0


def run_export(args) -> int:
    from ..agents.policy import resolve_checkpoint
    from ..checkpoint import read_checkpoint, write_pointer

    run, out = Path(args.run), Path(args.out)
    if out.exists():
        raise ConfigError(f"{out}: already exists (export writes a new directory)")
    ckpt = resolve_checkpoint(run)
    if read_checkpoint(ckpt).meta["policy"].get("brains", "none") != "none":  # a damaged one is not shipped
        return _export_atd(run, ckpt, out, args)
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "ckpt" / ckpt.name).mkdir(parents=True)
    for name in ("model.safetensors", "meta.json"):
        shutil.copy2(ckpt / name, tmp / "ckpt" / ckpt.name / name)
    for name in ("run.json", "metrics.jsonl"):
        if (run / name).is_file():
            shutil.copy2(run / name, tmp / name)
    write_pointer(tmp, {"best": f"ckpt/{ckpt.name}", "last": None, "exported_from": str(run)})
    tmp.rename(out)
    print(json.dumps({"out": str(out), "checkpoint": ckpt.name}))
    return 0


def _export_atd(run: Path, ckpt: Path, out: Path, args) -> int:
    """An ATD run's best checkpoint with its brains and LM inside ``out`` (PolicyAgent.save_pretrained)."""
    from ..agents.policy import load_policy_agent

    if not args.root:
        raise ConfigError(f"{run}: an ATD policy is exported with its brains: give --root (the root it trained on)")
    agent = load_policy_agent(ckpt, args.root)
    agent.save_pretrained(out, cache=args.cache, exported_from=str(run), checkpoint=ckpt.name)
    for name in ("run.json", "metrics.jsonl"):
        if (run / name).is_file():
            shutil.copy2(run / name, out / name)
    print(json.dumps({"out": str(out), "checkpoint": ckpt.name, "brains": agent.cfg.brains}))
    return 0
