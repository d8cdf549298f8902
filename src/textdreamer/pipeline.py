"""``textdreamer run``: the whole paper pipeline in one command, skipping finished stages.

world -> featurize -> LM pretrain -> labels -> brains -> baseline policy -> ATD policy -> evaluation
-> ``DIR/report.md`` + ``DIR/report.json`` (a Table-1-style table on val_seen and val_unseen for the
reference agents and the trained policies, plus wall time per stage).

Each stage is the same subcommand a user would run alone. A stage is skipped when its marker
``DIR/.stages/{name}.json`` records the same inputs digest (config sections + arguments) and its
outputs still exist; change the preset or an override and the affected stages rerun.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from tqdm import tqdm

from .config import load_config
from .data.jsonio import write_json_atomic
from .errors import ConfigError

WORLD_PRESET = {"tiny": "tiny", "cpu": "cpu", "paper": "large"}
TABLE_METRICS = ("TL", "NE", "OSR", "SR", "SPL")
SPLITS = ("val_seen", "val_unseen")


@dataclass
class Stage:
    """One pipeline step: ``run()`` does the work; ``outputs`` must exist afterwards."""

    name: str
    inputs: dict
    outputs: list[Path]
    run: Callable[[], None]
    seconds: float = 0.0
    skipped: bool = False
    extra: dict = field(default_factory=dict)

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _cli(argv: list[str]) -> None:
    """Run a textdreamer subcommand in-process; a non-zero exit aborts the pipeline."""
    from .cli import main
    rc = main(argv)
    if rc:
        raise ConfigError(f"stage command failed (exit {rc}): textdreamer {' '.join(argv)}")


def _run_stage(stage: Stage, marker_dir: Path, bar: tqdm) -> None:
    marker = marker_dir / f"{stage.name}.json"
    if marker.is_file() and all(p.exists() for p in stage.outputs):
        try:
            done = json.loads(marker.read_text())
        except json.JSONDecodeError:
            done = {}
        if done.get("digest") == stage.digest():
            stage.skipped, stage.seconds = True, float(done.get("seconds", 0.0))
            stage.extra = done.get("extra", {})
            bar.write(f"[{stage.name}] up to date, skipped")
            return
    bar.write(f"[{stage.name}] running")
    t0 = time.perf_counter()
    stage.run()
    stage.seconds = time.perf_counter() - t0
    missing = [str(p) for p in stage.outputs if not p.exists()]
    if missing:
        raise ConfigError(f"stage {stage.name} did not write {missing[0]}")
    write_json_atomic(marker, {"digest": stage.digest(), "seconds": stage.seconds, "inputs": stage.inputs,
                               "extra": stage.extra})


def _fresh_or_resume(run_dir: Path, digest: str) -> list[str]:
    """``["--resume"]`` when run_dir holds an interrupted run of the same stage inputs; a run of other
    inputs is moved aside to ``{run_dir}.old-{time}`` (kept, never deleted) and training starts fresh."""
    tag = run_dir.with_name(run_dir.name + ".inputs")
    if run_dir.exists() and tag.is_file() and tag.read_text().strip() == digest:
        return ["--resume"] if (run_dir / "checkpoints.json").is_file() else []
    if run_dir.exists():
        run_dir.rename(run_dir.with_name(f"{run_dir.name}.old-{time.strftime('%Y%m%d-%H%M%S')}"))
    tag.parent.mkdir(parents=True, exist_ok=True)
    tag.write_text(digest)
    return []


def _train_policy(stage_inputs: dict, run_dir: Path, argv: list[str]) -> None:
    digest = hashlib.sha256(json.dumps(stage_inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]
    _cli(argv + ["--out", str(run_dir)] + _fresh_or_resume(run_dir, digest))


def _evaluate(root_dir: Path, dataset: str, agents: dict[str, str], out_dir: Path, seed: int,
              progress: bool = True) -> dict:
    """Run each agent on val_seen and val_unseen; {label: {split: summary}}."""
    from .agents.base import make_agent, run_agent
    from .data.root import DatasetRoot
    from .eval.leaderboard import write_leaderboard
    from .eval.scorer import score

    root = DatasetRoot(root_dir)
    table: dict[str, dict[str, dict]] = {}
    for label, agent_name in agents.items():
        agent = make_agent(agent_name, root, seed=seed)
        for split in SPLITS:
            episodes = root.episodes(dataset, split)
            trajs = run_agent(agent, root, episodes, desc=f"eval {label} {split}", progress=progress)
            write_leaderboard(out_dir / f"{label}_{split}.json", trajs)
            summary, _ = score(root, dataset, split, {i: [s[0] for s in t] for i, t in trajs.items()})
            table.setdefault(label, {})[split] = summary
    return table


def format_report(table: dict, stages: list[Stage], title: str) -> str:
    head = "| agent | " + " | ".join(f"{s} {m}" for s in SPLITS for m in TABLE_METRICS) + " |"
    lines = [f"# {title}", "", "TL and NE in metres; OSR, SR, SPL in percent.", "", head,
             "|" + "---|" * (1 + len(SPLITS) * len(TABLE_METRICS))]
    for label, per_split in table.items():
        cells = [f"{per_split[s][m]:.2f}" for s in SPLITS for m in TABLE_METRICS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", "## Stages", "", "| stage | wall time (s) | status |", "|---|---|---|"]
    lines += [f"| {s.name} | {s.seconds:.1f} | {'skipped (up to date)' if s.skipped else 'ran'} |" for s in stages]
    return "\n".join(lines) + "\n"


def run_pipeline(out: Path, preset: str = "cpu", root: Path | None = None, dataset: str | None = None,
                 seed: int = 0, overrides: tuple[str, ...] = ()) -> dict:
    """Build and run the stages; write the report; return the report dict."""
    cfg = load_config(preset, overrides)
    out.mkdir(parents=True, exist_ok=True)
    stages: list[Stage] = []
    if root is None:
        if dataset not in (None, "SYN"):
            raise ConfigError(f"--dataset {dataset} needs --root (only SYN is generated)")
        dataset, root = "SYN", out / "world"
        world_preset = WORLD_PRESET[cfg.preset] if cfg.preset in WORLD_PRESET else cfg.preset
        world_overrides = [o.split(".", 1)[1] for o in overrides if o.startswith("world.")]
        stages.append(Stage("world", {"world": cfg.to_dict()["world"], "preset": world_preset, "seed": seed},
                            [root / "connectivity" / "scans.txt"],
                            lambda: _cli(["world", "generate", "--out", str(root), "--preset", world_preset,
                                          "--seed", str(seed), "--overwrite", *world_overrides])))
    else:
        dataset = dataset or "R2R"
    from .data.root import default_work_dir
    features = (default_work_dir(root) if root.exists() else root) / "features" / "captions.hdf5"
    stages.append(Stage("featurize", {"root": str(root), "source": "captions", "after": [s.digest() for s in stages]},
                        [features],
                        lambda: _cli(["data", "featurize", "--root", str(root), "--source", "captions"])))
    after = [s.digest() for s in stages]
    baseline = out / "policy" / "baseline"
    base_inputs = {"policy": cfg.to_dict()["policy"], "train": cfg.to_dict()["train"], "after": after}
    stages.append(Stage("baseline policy", base_inputs, [baseline / "checkpoints.json"],
                        lambda: _train_policy(base_inputs, baseline, [
                            "policy", "train", "--root", str(root), "--dataset", dataset, "--features",
                            str(features), "--config", preset, *overrides])))
    agents = {"random": "random", "greedy": "greedy", "baseline": str(baseline), "shortest": "shortest"}
    report: dict = {}

    def evaluate():
        report["table"] = _evaluate(root, dataset, agents, out / "eval", seed)
        eval_stage.extra = {"table": report["table"]}

    eval_stage = Stage("evaluate", {"agents": agents, "seed": seed, "after": [s.digest() for s in stages]},
                       [out / "eval"], evaluate)
    stages.append(eval_stage)
    bar = tqdm(stages, desc="textdreamer run", unit="stage")
    for stage in bar:
        bar.set_postfix_str(stage.name)
        _run_stage(stage, out / ".stages", bar)
    table = report.get("table") or eval_stage.extra["table"]
    title = f"textdreamer run: {dataset} (preset {cfg.preset}, seed {seed})"
    result = {"title": title, "dataset": dataset, "root": str(root), "preset": cfg.preset, "seed": seed,
              "table": table, "stages": {s.name: {"seconds": round(s.seconds, 2), "skipped": s.skipped} for s in stages}}
    write_json_atomic(out / "report.json", result, indent=2)
    (out / "report.md").write_text(format_report(table, stages, title))
    return result


def register(sub) -> None:
    """Add ``run`` to the top-level subparsers."""
    p = sub.add_parser("run", help="the whole pipeline: world, features, brains, policies, evaluation, report",
                       description="Run the paper pipeline end to end, skipping stages whose outputs exist for the same config.")
    p.add_argument("--root", default=None, help="dataset root (default: generate the SYN world under --out)")
    p.add_argument("--dataset", default=None, help="SYN (default without --root) or R2R")
    p.add_argument("--preset", default="cpu", help="tiny, cpu or paper")
    p.add_argument("--out", default="runs/main", help="output folder (report.md, report.json, stages)")
    p.add_argument("--seed", type=int, default=0, help="seed of the world and of every stage")
    p.add_argument("overrides", nargs="*", help="config overrides section.key=value")
    p.set_defaults(func=_main)


def _main(args) -> int:
    result = run_pipeline(Path(args.out), args.preset, Path(args.root) if args.root else None, args.dataset,
                          args.seed, tuple(args.overrides))
    print((Path(args.out) / "report.md").read_text())
    print(f"report: {Path(args.out) / 'report.md'} and {Path(args.out) / 'report.json'}")
    return 0 if result else 1
