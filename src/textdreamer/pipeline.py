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
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from .cli import main
from .config import load_config
from .data.jsonio import write_json_atomic
from .data.root import DatasetRoot, default_work_dir
from .errors import ConfigError
from .eval.leaderboard import write_leaderboard
from .eval.scorer import score
from .policy_config import PolicyConfig
from .train.run_log import read_events

WORLD_PRESET = {"tiny": "tiny", "cpu": "cpu", "paper": "large"}
BRAIN_KINDS = ("state", "imagination")
TABLE_METRICS = ("TL", "NE", "OSR", "SR", "SPL")
SPLITS = ("val_seen", "val_unseen")
PIPELINE_KEYS = ("brains", "state_brain", "imagination_brain", "brain_cache")  # policy keys run sets itself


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

    def __post_init__(self):
        self.built_digest = self.digest()  # what the later stages' "after" lists hold

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _cli(argv: list[str]) -> None:
    """Run a textdreamer subcommand in-process; a non-zero exit aborts the pipeline."""
    rc = main(argv)
    if rc:
        raise ConfigError(f"stage command failed (exit {rc}): textdreamer {' '.join(argv)}")


def _cli_parallel(jobs: dict[str, list[list[str]]], log_dir: Path, width: int) -> None:
    """Run jobs side by side (``width`` at a time); a job is a list of subcommands run one after the
    other, each as a child process on one thread with its output in ``log_dir/{job}.log``. A failure
    stops the other jobs and aborts with the failed log's last line."""
    if width <= 1 or len(jobs) == 1:
        for argvs in jobs.values():
            for argv in argvs:
                _cli(argv)
        return
    log_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    failed = threading.Event()
    procs: list[subprocess.Popen] = []

    def run_job(name: str, argvs: list[list[str]]) -> str | None:
        with open(log_dir / f"{name}.log", "w") as log:
            for argv in argvs:
                if failed.is_set():
                    return None
                proc = subprocess.Popen(
                    [sys.executable, "-m", "textdreamer.cli", *argv], stdout=log, stderr=subprocess.STDOUT, env=env
                )
                procs.append(proc)
                if proc.wait():
                    failed.set()
                    for other in procs:
                        if other.poll() is None:
                            other.terminate()
                    return f"exit {proc.returncode}"
        return None

    with ThreadPoolExecutor(max_workers=width) as pool:
        results = {name: pool.submit(run_job, name, argvs) for name, argvs in jobs.items()}
    for name, fut in results.items():
        if fut.result():
            lines = (log_dir / f"{name}.log").read_text(errors="replace").strip().splitlines()
            raise ConfigError(
                f"stage job {name} failed ({fut.result()}; log {log_dir / f'{name}.log'}): {lines[-1] if lines else ''}"
            )


def _is_off(value) -> bool:
    return value is None or value == 0 or value == "" or value == []  # (False == 0)


def _compatible(done, now) -> bool:
    """True when the stage inputs ``now`` equal the stored ``done`` but for keys ``done`` lacks whose
    value is off (False, 0, "", [], None): a config key added since, at a default that keeps the old
    behaviour. Anything else (a changed value, a removed key, a new key switched on) is a difference."""
    if isinstance(done, dict) and isinstance(now, dict):
        if done.keys() - now.keys() or any(not _is_off(now[k]) for k in now.keys() - done.keys()):
            return False
        return all(_compatible(done[k], now[k]) for k in done)
    return done == now


def _run_stage(stage: Stage, marker_dir: Path, bar: tqdm, later: list[Stage]) -> None:
    """Skip the stage when its marker says it finished with the same (or compatible) inputs; else run it.

    A stage skipped as compatible keeps its stored digest. Whenever a stage's final digest differs from
    the one it was built with (compatible, or an earlier stage's digest changed in its ``after``), the
    ``after`` lists of the ``later`` stages are rewritten to it, so they (and the training directories'
    resume tags) match their markers as before."""
    try:
        _skip_or_run(stage, marker_dir, bar)
    finally:
        final = stage.digest()
        if final != stage.built_digest:
            for st in later:
                if stage.built_digest in st.inputs.get("after", []):
                    st.inputs["after"] = [final if d == stage.built_digest else d for d in st.inputs["after"]]


def _skip_or_run(stage: Stage, marker_dir: Path, bar: tqdm) -> None:
    marker = marker_dir / f"{stage.name}.json"
    if marker.is_file() and all(p.exists() for p in stage.outputs):
        try:
            done = json.loads(marker.read_text())
        except json.JSONDecodeError:
            done = {}
        same = done.get("digest") == stage.digest()
        if (
            not same
            and done.get("digest")
            and "inputs" in done
            and _compatible(done["inputs"], json.loads(json.dumps(stage.inputs, default=str)))
        ):
            stage.inputs, same = done["inputs"], True  # its digest stays the stored one (the later stages get it)
        if same:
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
    write_json_atomic(
        marker, {"digest": stage.digest(), "seconds": stage.seconds, "inputs": stage.inputs, "extra": stage.extra}
    )


def _fresh_or_resume(run_dir: Path, digest: str) -> list[str]:
    """``["--resume"]`` when run_dir holds an interrupted run of the same stage inputs; a run of other
    inputs is moved aside to ``{run_dir}.old-{time}`` (kept, never deleted) and training starts fresh."""
    tag = run_dir.with_name(run_dir.name + ".inputs")
    if run_dir.exists() and tag.is_file() and tag.read_text().strip() == digest:
        resumable = (run_dir / "checkpoints.json").is_file() or (run_dir / "state.json").is_file()
        return ["--resume"] if resumable else []
    if run_dir.exists():
        run_dir.rename(run_dir.with_name(f"{run_dir.name}.old-{time.strftime('%Y%m%d-%H%M%S')}"))
    tag.parent.mkdir(parents=True, exist_ok=True)
    tag.write_text(digest)
    return []


def _training_argv(stage_inputs: dict, run_dir: Path, argv: list[str]) -> list[str]:
    """``argv --out run_dir`` plus ``--resume`` for an interrupted run of the same inputs."""
    digest = hashlib.sha256(json.dumps(stage_inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return argv + ["--out", str(run_dir)] + _fresh_or_resume(run_dir, digest)


def _evaluate(
    root_dir: Path,
    dataset: str,
    agents: dict[str, str],
    out_dir: Path,
    seed: int,
    progress: bool = True,
    splits: tuple[str, ...] = SPLITS,
) -> dict:
    """Run each agent on ``splits`` (default val_seen and val_unseen); {label: {split: summary}}."""
    from .agents.base import run_agent
    from .agents.registry import make_agent

    root = DatasetRoot(root_dir)
    table: dict[str, dict[str, dict]] = {}
    for label, agent_name in agents.items():
        agent = make_agent(agent_name, root, seed=seed)
        for split in splits:
            episodes = root.episodes(dataset, split)
            trajs = run_agent(agent, root, episodes, desc=f"eval {label} {dataset} {split}", progress=progress)
            write_leaderboard(out_dir / f"{label}_{split}.json", trajs)
            summary, _ = score(root, dataset, split, {i: [s[0] for s in t] for i, t in trajs.items()})
            table.setdefault(label, {})[split] = summary
    return table


def format_report(table: dict, stages: list[Stage], title: str, result: dict | None = None) -> str:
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
                    f"- {kind} brain: val_unseen loss {b['val_loss']:.3f}, token accuracy "
                    f"{100 * b['val_token_acc']:.1f}% after {b['step']} steps"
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
    lines += ["", "## Stages", "", "| stage | wall time (s) | status |", "|---|---|---|"]
    lines += [f"| {s.name} | {s.seconds:.1f} | {'skipped (up to date)' if s.skipped else 'ran'} |" for s in stages]
    return "\n".join(lines) + "\n"


def run_pipeline(
    out: Path,
    preset: str = "cpu",
    root: Path | None = None,
    dataset: str | None = None,
    seed: int = 0,
    overrides: tuple[str, ...] = (),
) -> dict:
    """Build and run the stages; write the report; return the report dict."""
    cfg = load_config(preset, overrides)
    rc = cfg.run
    for key in PIPELINE_KEYS:  # the pipeline trains the brains and sets these itself for the ATD row
        if getattr(cfg.policy, key) != getattr(PolicyConfig, key):  # (an override, bare key or YAML preset)
            raise ConfigError(
                f"config key policy.{key}: textdreamer run sets policy.{key} itself "
                "(baseline: none; ATD: both, with the brains it trains)"
            )
    if root is not None and not root.is_dir():
        raise ConfigError(f"{root}: dataset root not found (--root)")
    out.mkdir(parents=True, exist_ok=True)
    stages: list[Stage] = []
    user = [o for o in overrides if not o.startswith(("run.", "world."))]  # passed on to every stage command

    def after() -> list[str]:
        return [st.digest() for st in stages]

    if root is None:
        if dataset not in (None, "SYN"):
            raise ConfigError(f"--dataset {dataset} needs --root (only SYN is generated)")
        dataset, root = "SYN", out / "world"
        world_preset = WORLD_PRESET[cfg.preset] if cfg.preset in WORLD_PRESET else cfg.preset
        world_overrides = [o.split(".", 1)[1] for o in overrides if o.startswith("world.")]
        stages.append(
            Stage(
                "world",
                {"world": cfg.to_dict()["world"], "preset": world_preset, "seed": seed},
                [root / "connectivity" / "scans.txt"],
                lambda: _cli(
                    [
                        "world",
                        "generate",
                        "--out",
                        str(root),
                        "--preset",
                        world_preset,
                        "--seed",
                        str(seed),
                        "--overwrite",
                        *world_overrides,
                    ]
                ),
            )
        )
    else:
        dataset = dataset or "R2R"
    work = default_work_dir(root) if root.exists() else root
    features = work / "features" / "captions.hdf5"

    def featurize():  # the root's work folder is shared by every run on it: reuse a finished feature file
        if not features.is_file():  # (data featurize writes it atomically: present means complete)
            _cli(["data", "featurize", "--root", str(root), "--source", "captions"])

    stages.append(
        Stage("featurize", {"root": str(root), "source": "captions", "after": after()}, [features], featurize)
    )

    # ---- stage 1: the embedded LM, labels, both brains, their embedding cache -------------------
    lm_dir = out / "lm"
    lm_steps = [f"lm.steps={rc.lm_steps}"] if rc.lm_steps else []
    stages.append(
        Stage(
            "lm pretrain",
            {"lm": cfg.to_dict()["lm"], "steps": lm_steps, "after": after()},
            [lm_dir / "pretrain_metrics.json"],
            lambda: _cli(
                [
                    "lm",
                    "pretrain",
                    "--root",
                    str(root),
                    "--dataset",
                    dataset,
                    "--config",
                    preset,
                    "--out",
                    str(lm_dir),
                    *user,
                    *lm_steps,
                ]
            ),
        )
    )

    def collect():
        for kind in BRAIN_KINDS:
            _cli(["labels", "collect", "--root", str(root), "--dataset", dataset, "--brain", kind])

    stages.append(Stage("labels", {"dataset": dataset, "after": after()}, [work / "labels"], collect))
    brain_dirs = {k: out / "brains" / k for k in BRAIN_KINDS}
    brain_steps = [f"brain.steps={rc.brain_steps}"] if rc.brain_steps else []
    cache_args = ["--hops", str(rc.cache_hops), "--split", *rc.cache_splits] + (
        ["--path-headings"] if rc.cache_path_headings else []
    )
    brain_inputs = {"brain": cfg.to_dict()["brain"], "steps": brain_steps, "cache": cache_args, "after": after()}

    def brains_and_caches():
        jobs = {}
        for k, d in brain_dirs.items():
            # no cache is deleted: its keys carry the brain digest, so a resumed brain reuses its entries and
            # `brain cache` skips them; a brain of other inputs starts in a fresh directory (the old one is kept)
            jobs[f"brain_{k}"] = [
                _training_argv(
                    {**brain_inputs, "kind": k},
                    d,
                    [
                        "brain",
                        "train",
                        "--brain",
                        k,
                        "--root",
                        str(root),
                        "--dataset",
                        dataset,
                        "--lm",
                        str(lm_dir),
                        "--features",
                        str(features),
                        "--config",
                        preset,
                        *user,
                        *brain_steps,
                    ],
                ),
                [
                    "brain",
                    "cache",
                    "--brain",
                    str(d),
                    "--root",
                    str(root),
                    "--dataset",
                    dataset,
                    *cache_args,
                    "--out",
                    str(d / "cache.h5"),
                ],
            ]
        _cli_parallel(jobs, out / "logs", rc.jobs)

    stages.append(
        Stage(
            "brains + cache",
            brain_inputs,
            [p for d in brain_dirs.values() for p in (d / "state.json", d / "cache.h5")],
            brains_and_caches,
        )
    )

    # ---- stage 2: baseline and ATD policies (same encoder, features, iterations, seed) -------------
    policy_dirs = {"baseline": out / "policy" / "baseline", "ATD": out / "policy" / "atd"}
    iters = [f"train.iterations={rc.policy_iterations}"] if rc.policy_iterations else []
    if rc.policy_val_points:  # a curve with that many points, whatever the budget
        iters.append(
            f"train.val_every={max(1, (rc.policy_iterations or cfg.train.iterations) // rc.policy_val_points)}"
        )
    common = [
        "policy",
        "train",
        "--root",
        str(root),
        "--dataset",
        dataset,
        "--features",
        str(features),
        "--config",
        preset,
        "--quiet",
        *user,
        *iters,
        f"train.seed={seed}",
    ]
    atd = [
        "policy.brains=both",
        f"policy.state_brain={brain_dirs['state']}",
        f"policy.imagination_brain={brain_dirs['imagination']}",
    ]  # each brain's own cache.h5
    policy_inputs = {
        "policy": cfg.to_dict()["policy"],
        "train": cfg.to_dict()["train"],
        "iters": iters,
        "after": after(),
    }

    def train_policies():
        _cli_parallel(
            {
                "policy_baseline": [_training_argv(policy_inputs, policy_dirs["baseline"], common)],
                "policy_atd": [_training_argv({**policy_inputs, "atd": atd}, policy_dirs["ATD"], common + atd)],
            },
            out / "logs",
            rc.jobs,
        )

    stages.append(
        Stage("policies", policy_inputs, [d / "checkpoints.json" for d in policy_dirs.values()], train_policies)
    )

    agents = {
        "random": "random",
        "greedy": "greedy",
        "baseline": str(policy_dirs["baseline"]),
        "ATD": str(policy_dirs["ATD"]),
        "shortest": "shortest",
    }
    report: dict = {}

    def evaluate():
        report["table"] = _evaluate(root, dataset, agents, out / "eval", seed)
        eval_stage.extra = {"table": report["table"]}

    eval_stage = Stage("evaluate", {"agents": agents, "seed": seed, "after": after()}, [out / "eval"], evaluate)
    stages.append(eval_stage)
    zs_stage = None
    if dataset == "R2R" and rc.zero_shot:
        zs_agents = {k: v for k, v in agents.items() if k != "greedy"}

        def zero_shot():
            report["zero_shot"] = zero_shot_table(root, zs_agents, out / "zero_shot", seed, rc.zero_shot, rc.r4r_paths)
            zs_stage.extra = {"zero_shot": report["zero_shot"]}

        zs_stage = Stage(
            "zero-shot",
            {"agents": zs_agents, "datasets": rc.zero_shot, "r4r_paths": rc.r4r_paths, "seed": seed, "after": after()},
            [out / "zero_shot"],
            zero_shot,
        )
        stages.append(zs_stage)
    if rc.figures:
        fig_dir = out / "figures"
        stages.append(
            Stage(
                "figures", {"after": after()}, [fig_dir], lambda: _figures(fig_dir, root, dataset, policy_dirs, report)
            )
        )
    bar = tqdm(stages, desc="textdreamer run", unit="stage")
    for i, stage in enumerate(bar):
        bar.set_postfix_str(stage.name)
        _run_stage(stage, out / ".stages", bar, stages[i + 1 :])
    table = report.get("table") or eval_stage.extra["table"]
    zero_shot = (report.get("zero_shot") or zs_stage.extra.get("zero_shot")) if zs_stage else None
    title = f"textdreamer run: {dataset} (preset {cfg.preset}, seed {seed})"
    result = {
        "title": title,
        "dataset": dataset,
        "root": str(root),
        "preset": cfg.preset,
        "seed": seed,
        "table": table,
        "zero_shot": zero_shot,
        "step_cost": step_cost(policy_dirs),
        "stages": {s.name: {"seconds": round(s.seconds, 2), "skipped": s.skipped} for s in stages},
        "brains": {k: _brain_summary(d) for k, d in brain_dirs.items()},
        "lm": _json_or_none(lm_dir / "pretrain_metrics.json", ("heldout_loss", "unigram_baseline", "steps")),
        "figures": sorted(str(p) for p in (out / "figures").glob("*.png")),
    }
    write_json_atomic(out / "report.json", result, indent=2)
    (out / "report.md").write_text(format_report(table, stages, title, result))
    return result


def zero_shot_table(
    root: Path, agents: dict[str, str], out_dir: Path, seed: int, datasets: list[str], r4r_paths: int
) -> dict:
    """Supplementary Table 1: the R2R-trained agents on other datasets' val_unseen, zero-shot.

    REVERIE (success: the target object visible from the final viewpoint) and R4R (joined R2R paths,
    generated here by ``data make-r4r`` with at most ``r4r_paths`` paths, seeded; scored with nDTW, sDTW,
    CLS as well). Returns {dataset: {label: summary}}; leaderboard files under ``out_dir/{dataset}/``.
    """
    out: dict[str, dict] = {}
    for ds in datasets:  # (run.zero_shot is checked when the config loads: REVERIE, R4R)
        if ds == "R4R":
            _cli(
                [
                    "data",
                    "make-r4r",
                    "--root",
                    str(root),
                    "--splits",
                    "val_unseen",
                    "--seed",
                    str(seed),
                    *(["--max-per-split", str(r4r_paths)] if r4r_paths else []),
                ]
            )
        table = _evaluate(root, ds, agents, out_dir / ds, seed, splits=("val_unseen",))
        out[ds] = {label: per_split["val_unseen"] for label, per_split in table.items()}
    return out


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


def _json_or_none(path: Path, keys: tuple[str, ...]) -> dict | None:
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    return {k: d.get(k) for k in keys}


def _brain_summary(brain_dir: Path) -> dict | None:
    """Best validation of a trained brain (loss and token accuracy on val_unseen labels)."""
    st = _json_or_none(brain_dir / "state.json", ("step", "best", "wall_s"))
    if st is None or not st.get("best"):
        return st
    best = st["best"]
    return {
        "step": st["step"],
        "val_loss": best.get("val_loss"),
        "val_token_acc": best.get("val_token_acc"),
        "wall_s": st.get("wall_s"),
    }


def _figures(fig_dir: Path, root: Path, dataset: str, policy_dirs: dict[str, Path], report: dict) -> None:
    """Fig. 4 (SR/SPL over iterations, baseline vs ATD), Fig. 3 (SGCA attention at a step of the first
    val_unseen episode) and that episode's trajectory with the per-step state and imagination text."""
    from .viz.episode import plot_episode
    from .viz.figures import attention_maps, plot_attention, plot_curves

    fig_dir.mkdir(parents=True, exist_ok=True)
    plot_curves(
        [policy_dirs[k] for k in policy_dirs], "val_unseen", fig_dir / "curves_val_unseen.png", labels=list(policy_dirs)
    )
    droot = DatasetRoot(root)
    episode = droot.episodes(dataset, "val_unseen")[0]
    plot_attention(
        attention_maps(policy_dirs["ATD"], droot, dataset, "val_unseen", episode.instr_id, 0),
        fig_dir / "sgca_attention.png",
    )
    plot_episode(droot, dataset, "val_unseen", policy_dirs["ATD"], episode.instr_id, fig_dir / "episode_atd.png")


def register(sub) -> None:
    """Add ``run`` to the top-level subparsers."""
    p = sub.add_parser(
        "run",
        help="the whole pipeline: world, features, brains, policies, evaluation, report",
        description="Run the paper pipeline end to end, skipping stages whose outputs exist for the same config.",
    )
    p.add_argument("--root", default=None, help="dataset root (default: generate the SYN world under --out)")
    p.add_argument("--dataset", default=None, help="SYN (default without --root) or R2R")
    p.add_argument("--preset", default="cpu", help="tiny, cpu or paper")
    p.add_argument("--out", default="runs/main", help="output folder (report.md, report.json, stages)")
    p.add_argument("--seed", type=int, default=0, help="seed of the world and of every stage")
    p.add_argument("overrides", nargs="*", help="config overrides section.key=value")
    p.set_defaults(func=_main)


def _main(args) -> int:
    result = run_pipeline(
        Path(args.out),
        args.preset,
        Path(args.root) if args.root else None,
        args.dataset,
        args.seed,
        tuple(args.overrides),
    )
    print((Path(args.out) / "report.md").read_text())
    print(f"report: {Path(args.out) / 'report.md'} and {Path(args.out) / 'report.json'}")
    return 0 if result else 1
