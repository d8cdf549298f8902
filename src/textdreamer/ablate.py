"""``textdreamer ablate``: the paper's ablation tables, every row trained and scored over several seeds.

Tables (rows differ only by the policy keys the table names; everything else is one shared config):

    brains     paper Table 4        policy.brains = none | state | imagination | both, the control
                                    blind (both brains' blind twins, see below) and the upper bound
                                    oracle (both, policy.brain_serve=oracle: the LM encoding of the
                                    true label texts instead of the brains', agents/oracle_source.py)
    layers     paper Table 5        policy.brains=both, policy.sgca_layers = 1 | 2 | 3 | 4
    structure  supplementary Tab. 2 policy.brains=both, policy.sgca_variant = left_to_right | right_to_left | parallel

The layers and structure tables have each row in both SGCA forms: ``1`` ... ``4`` and ``left_to_right``,
``right_to_left`` are the paper form (``policy.sgca_form=paper``, Eq. 6-8), ``1-residual_ln`` ... and
``left_to_right-residual_ln``, ``right_to_left-residual_ln`` the residual_ln variant (``parallel`` has no
SGCA layer, so no form); ``--rows`` picks a subset (e.g. ``--rows 1,2,3,4`` for the paper's table).

The ``blind`` row of the brains table is ``both`` on the given brains' blind twins: each trained as its
brain was (the brain's stored config, LM, labels and features) with ``brain.zero_visual=true`` (no view
input), into ``DIR/brains/blind_{kind}`` with its own ``cache.h5`` (filled along every path of the
dataset); a twin of other inputs is moved aside and retrained, an interrupted one resumes.

All rows share the features, iterations, seeds (``train.seed`` = 0..N-1) and one instruction encoder
(``policy.text_encoder=lm`` by default when a brain is given, so the none row reads the instruction
the same way as the ATD rows). Runs go to ``DIR/{table}/{row}/seed{s}``; a finished run is skipped, an
interrupted one resumes, a run of other inputs is moved aside (``pipeline._fresh_or_resume``). Each
run's best checkpoint is decoded greedily on val_seen and val_unseen and scored with the reference
scorer (``pipeline._evaluate``); scores are cached per checkpoint in ``DIR/{table}/{row}/eval``.
``DIR/{table}/report.md`` / ``report.json``: mean ± 95% Student-t half-width per row, split and metric.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.util
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from .config import load_config
from .data.jsonio import read_json, write_json_atomic
from .errors import ConfigError
from .pipeline import SPLITS, TABLE_METRICS, _evaluate, _fresh_or_resume

BLIND = "blind"  # brains-table row on the blind twins of the given brains (policy.brains=both)
ORACLE = "oracle"  # brains-table row with both brains served as oracle (their LM on the label texts)
BRAIN_KEYS = {
    "state": ("state_brain",),
    "imagination": ("imagination_brain",),
    "both": ("state_brain", "imagination_brain"),
    "none": (),
}


@dataclass(frozen=True)
class Table:
    """One ablation table: its row names, the overrides of each row, and the keys the rows own."""

    title: str
    column: str  # header of the row-name column
    rows: dict[str, tuple[str, ...]]
    keys: tuple[str, ...]


def _both_forms(rows: dict[str, tuple[str, ...]], formless: dict | None = None) -> dict[str, tuple[str, ...]]:
    """Each row in the paper SGCA form (its own name) and as ``{name}-residual_ln``; ``formless`` rows once."""
    paper = {k: (*v, "policy.sgca_form=paper") for k, v in rows.items()}
    variant = {f"{k}-residual_ln": (*v, "policy.sgca_form=residual_ln") for k, v in rows.items()}
    return {**paper, **(formless or {}), **variant}


TABLES = {
    "brains": Table(
        "Table 4: effect of the state and imagination brains",
        "brains",
        {
            **{b: (f"policy.brains={b}",) for b in ("none", "state", "imagination", "both")},
            BLIND: ("policy.brains=both",),
            ORACLE: ("policy.brains=both", "policy.brain_serve=oracle"),
        },
        ("policy.brains",),
    ),
    "layers": Table(
        "Table 5: number of SGCA layers",
        "SGCA layers",
        _both_forms({str(k): ("policy.brains=both", f"policy.sgca_layers={k}") for k in (1, 2, 3, 4)}),
        ("policy.brains", "policy.sgca_layers", "policy.sgca_form"),
    ),
    "structure": Table(
        "Supplementary Table 2: SGCA structure",
        "SGCA structure",
        _both_forms(
            {v: ("policy.brains=both", f"policy.sgca_variant={v}") for v in ("left_to_right", "right_to_left")},
            {"parallel": ("policy.brains=both", "policy.sgca_variant=parallel")},
        ),
        ("policy.brains", "policy.sgca_variant", "policy.sgca_form"),
    ),
}


def mean_ci(values, confidence: float = 0.95) -> tuple[float, float | None]:
    """Mean and Student-t confidence half-width (n-1 dof) of ``values``; half-width None for one value."""
    from scipy.stats import t

    vals = [float(v) for v in values]
    n = len(vals)
    if n == 0:
        raise ValueError("mean_ci of no values")
    mean = sum(vals) / n
    if n == 1:
        return mean, None
    sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1))
    return mean, float(t.ppf(0.5 + confidence / 2, n - 1)) * sd / math.sqrt(n)


def _sets(overrides, key: str) -> bool:
    """Whether an override sets ``section.key`` (written in full or as the bare key)."""
    return any(ov.split("=", 1)[0] in (key, key.split(".", 1)[1]) for ov in overrides)


def blind_dir(out: Path, kind: str) -> Path:
    """Where the ablation trains the blind twin of its ``kind`` brain."""
    return out / "brains" / f"blind_{kind}"


def plan_rows(
    table: str, rows: str | None, seeds: int, preset: str, overrides: tuple[str, ...], out: Path | None = None
) -> tuple:
    """Validate the arguments; ``(Table, {row: Config}, shared overrides)`` before anything runs.

    The returned Table's ``blind`` row names the twins' directories under ``out`` (:func:`blind_dir`)."""
    if table not in TABLES:
        raise ConfigError(f"--table {table!r}: unknown table (choose from {', '.join(TABLES)})")
    tab = TABLES[table]
    names = [r.strip() for r in rows.split(",") if r.strip()] if rows else list(tab.rows)
    bad = [r for r in names if r not in tab.rows]
    if bad or not names:
        raise ConfigError(
            f"--rows {rows!r}: unknown row {bad[0] if bad else '(none)'!r} of table {table} "
            f"(rows: {', '.join(tab.rows)})"
        )
    if seeds < 1:
        raise ConfigError(f"--seeds {seeds}: need at least 1 seed")
    for key in (*tab.keys, "train.seed"):
        if _sets(overrides, key):
            raise ConfigError(f"override of {key}: the ablation sets it per row/seed (--table {table}, --seeds)")
    shared = list(overrides)
    base = load_config(preset, shared)
    if not _sets(overrides, "policy.text_encoder") and (base.policy.state_brain or base.policy.imagination_brain):
        shared.append("policy.text_encoder=lm")  # one encoder for every row, the brains' LM
    cfgs = {}
    for name in dict.fromkeys(names):
        cfg = load_config(preset, [*shared, *tab.rows[name]])
        for key in BRAIN_KEYS.get(cfg.policy.brains, ()):
            path = getattr(cfg.policy, key)
            if not path:
                raise ConfigError(
                    f"row {name} of --table {table} (policy.brains={cfg.policy.brains}) "
                    f"needs policy.{key}=DIR (a trained brain)"
                )
            if not Path(path).is_dir():
                raise ConfigError(f"policy.{key}={path}: not a brain directory")
        if table == "brains" and name == BLIND:
            twins = tuple(f"policy.{k}_brain={blind_dir(out or Path('.'), k)}" for k in ("state", "imagination"))
            tab = dataclasses.replace(
                tab, rows={**tab.rows, BLIND: (*tab.rows[BLIND], *twins, "policy.brain_cache=''")}
            )
            cfg = load_config(preset, [*shared, *tab.rows[name]])
        cfgs[name] = cfg
    return tab, cfgs, shared


def train_blind_twin(sighted: Path, twin: Path, root: Path, dataset: str, pool: int = 0) -> str:
    """Train (or resume, or skip) the blind twin of brain ``sighted`` into ``twin`` and fill its cache.

    Returns "skipped", "resumed" or "trained". The twin's inputs are the sighted brain's (stored config
    with ``zero_visual=true``, LM, labels, features); a twin of other inputs is moved aside."""
    from .brain_config import BrainConfig
    from .brains.cache import brain_cache_writer
    from .brains.trained import STATE, lm_path
    from .data.root import DatasetRoot
    from .train.brain_trainer import train_brain

    meta = read_json(sighted / STATE)
    cfg = BrainConfig(**{**meta["config"], "zero_visual": True})
    inputs = {k: meta[k] for k in ("kind", "dataset", "lm_fingerprint", "features")} | {"config": meta["config"]}
    _fresh_or_resume(twin, hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16])
    state = read_json(twin / STATE) if (twin / STATE).is_file() else None
    status = "skipped" if state and state["step"] >= cfg.steps else "resumed" if state else "trained"
    droot = DatasetRoot(root)
    if status != "skipped":
        train_brain(
            meta["kind"],
            droot,
            meta["dataset"],
            lm_path(sighted, meta),
            cfg,
            twin,
            meta["features"],
            bool(state),
            log=lambda *_: None,
        )
    with brain_cache_writer(twin, droot, pool=pool) as cache:  # the twin was trained on the sighted one's features
        for split in droot.datasets().get(dataset, []):
            # the paths' own (viewpoint, heading) pairs, as make run fills the sighted brains' caches:
            # the rest is encoded on demand (the same states, only later)
            cache.fill(droot.episodes(dataset, split), k_hops=0, path_headings=True, progress=False)
    return status


def _brain_digests(cfg) -> str:
    """The best-checkpoint digests of the row's brains (a retrained brain changes the run's inputs);
    served as oracle, the fingerprints of their LMs (the brains' weights are not used)."""
    from .brains.trained import STATE

    dirs = [getattr(cfg.policy, k) for k in BRAIN_KEYS.get(cfg.policy.brains, ())]
    if cfg.policy.brain_serve == "oracle":
        return "oracle:" + ",".join(str(read_json(Path(d) / STATE).get("lm_fingerprint")) for d in dirs)
    return ",".join(str((read_json(Path(d) / STATE).get("best") or {}).get("digest")) for d in dirs)


def _last_iteration(run_dir: Path) -> int | None:
    """Iteration of the run's last intact resumable checkpoint (None: no checkpoint yet)."""
    from .checkpoint import first_intact, read_pointer

    pointer = read_pointer(run_dir)
    if not pointer.get("last"):
        return None
    ck, _ = first_intact(run_dir, [pointer["last"], pointer.get("previous")])
    return int(ck.state["trainer"]["iteration"])


def _train(cfg, root: Path, dataset: str, features: str | None, run_dir: Path, digest: str) -> str:
    """Train (or resume, or skip) one run of inputs ``digest``; returns "skipped", "resumed" or "trained"."""
    _fresh_or_resume(run_dir, digest)  # moves a run of other inputs aside
    done = _last_iteration(run_dir)
    if done == cfg.train.iterations:
        return "skipped"
    from .train.policy_trainer import PolicyTrainer

    # resume=True also starts fresh when the run has no checkpoint yet (killed before the first)
    PolicyTrainer(cfg, root, dataset, run_dir, features=features, progress=False).run(resume=True)
    return "trained" if done is None else "resumed"


def _scores(root: Path, dataset: str, run_dir: Path, eval_dir: Path, seed: int, digest: str) -> tuple[dict, bool]:
    """``({split: summary}, from_cache)`` of the run's best checkpoint, cached in ``eval_dir/seed{s}.json``."""
    from .checkpoint import read_pointer

    pointer = read_pointer(run_dir)
    key = {
        "inputs": digest,
        "best": pointer.get("best"),
        "best_iteration": pointer.get("best_iteration"),
        "last": pointer.get("last"),
        "seed": seed,
    }
    cache = eval_dir / f"seed{seed}.json"
    if cache.is_file():
        old = read_json(cache)
        if old.get("key") == key:
            return old["summary"], True
    label = f"seed{seed}"
    summary = _evaluate(root, dataset, {label: str(run_dir)}, eval_dir, seed, progress=False)[label]
    write_json_atomic(cache, {"key": key, "summary": summary}, indent=1)
    return summary, False


def aggregate(per_seed: dict[int, dict]) -> dict:
    """``{split: {metric: {"mean", "ci95", "values"}}}`` over the seeds' ``{split: summary}``."""
    out: dict = {}
    for split in SPLITS:
        for m in TABLE_METRICS:
            values = [per_seed[s][split][m] for s in sorted(per_seed)]
            mean, half = mean_ci(values)
            out.setdefault(split, {})[m] = {"mean": mean, "ci95": half, "values": values}
    return out


PAIRED_METRICS = ("SR", "SPL")


def _cell(c: dict, sign: str = "") -> str:
    """``mean ± half-width`` of an aggregate cell (``sign="+"``: signed), ``mean (n=1)`` for one seed."""
    mean = f"{c['mean']:{sign}.2f}"
    return f"{mean} ± {c['ci95']:.2f}" if c["ci95"] is not None else f"{mean} (n=1)"


def paired_differences(rows: dict[str, dict], reference: str) -> dict[str, dict]:
    """``{row: {split: {metric: {"mean", "ci95", "values"}}}}``: per seed, the row's score minus the
    ``reference`` row's of the same seed (SR and SPL), with a Student-t interval over the seeds."""
    ref = rows[reference]["metrics"]
    out: dict[str, dict] = {}
    for name, row in rows.items():
        if name == reference:
            continue
        for split in SPLITS:
            for m in PAIRED_METRICS:
                diffs = [a - b for a, b in zip(row["metrics"][split][m]["values"], ref[split][m]["values"])]
                mean, half = mean_ci(diffs)
                out.setdefault(name, {}).setdefault(split, {})[m] = {"mean": mean, "ci95": half, "values": diffs}
    return out


def format_paired(reference: str, paired: dict[str, dict], n: int) -> str:
    """Markdown of :func:`paired_differences`: one row per ablation row, ``mean ± half-width``."""
    head = "| row | " + " | ".join(f"{s} {m}" for s in SPLITS for m in PAIRED_METRICS) + " |"
    lines = [
        "",
        f"## Paired differences vs {reference} (same seed; mean ± 95% half-width over {n} seeds)",
        "",
        head,
        "|" + "---|" * (1 + len(SPLITS) * len(PAIRED_METRICS)),
    ]
    for name, per in paired.items():
        lines.append(f"| {name} | " + " | ".join(_cell(per[s][m], "+") for s in SPLITS for m in PAIRED_METRICS) + " |")
    return "\n".join(lines) + "\n"


def format_table(title: str, column: str, rows: dict[str, dict], n: int) -> str:
    """Markdown: rows = ablation rows, columns = split x metric, cells ``mean ± half-width``."""

    head = f"| {column} | " + " | ".join(f"{s} {m}" for s in SPLITS for m in TABLE_METRICS) + " |"
    note = (
        f"mean ± 95% confidence half-width (Student t, {n - 1} dof) over {n} seeds"
        if n > 1
        else "one seed (n=1): means only"
    )
    lines = [
        f"# {title}",
        "",
        f"TL and NE in metres; OSR, SR, SPL in percent; {note}.",
        "",
        head,
        "|" + "---|" * (1 + len(SPLITS) * len(TABLE_METRICS)),
    ]
    for name, agg in rows.items():
        lines.append(f"| {name} | " + " | ".join(_cell(agg[s][m]) for s in SPLITS for m in TABLE_METRICS) + " |")
    return "\n".join(lines) + "\n"


@contextlib.contextmanager
def _quiet_hf():
    """Silence transformers' per-load progress bars (the LM encoder is reloaded by every run)."""
    if importlib.util.find_spec("transformers") is None:
        yield
        return
    from transformers.utils import logging as hf_logging

    was = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if was:
            hf_logging.enable_progress_bar()


def run_ablation(
    table: str,
    root: Path,
    dataset: str,
    preset: str,
    seeds: int,
    out: Path,
    rows: str | None = None,
    overrides: tuple[str, ...] = (),
    features: str | None = None,
    progress: bool = True,
) -> dict:
    """Train and score every (row, seed) run; write ``out/{table}/report.{md,json}``; return the report."""
    tab, cfgs, shared = plan_rows(table, rows, seeds, preset, tuple(overrides), out)
    tdir = out / table
    report_rows: dict[str, dict] = {}
    with _quiet_hf(), tqdm(total=len(cfgs) * seeds, desc=f"ablate {table}", unit="run", disable=not progress) as bar:
        for name, row_cfg in cfgs.items():
            per_seed, runs, twins = {}, {}, {}
            if table == "brains" and name == BLIND:
                base = load_config(preset, shared).policy
                for kind in ("state", "imagination"):
                    bar.set_postfix_str(f"blind {kind} brain")
                    twins[kind] = train_blind_twin(
                        Path(getattr(base, f"{kind}_brain")), blind_dir(out, kind), root, dataset, base.cache_pool
                    )
                    bar.write(f"[blind {kind} brain] {twins[kind]} -> {blind_dir(out, kind)}")
            for s in range(seeds):
                bar.set_postfix_str(f"{name} seed{s}")
                cfg = load_config(preset, [*shared, *tab.rows[name], f"train.seed={s}"])
                run_dir = tdir / name / f"seed{s}"
                digest = (
                    f"{cfg.digest('policy', 'train')}:{dataset}:{root.resolve()}:{features or ''}:{_brain_digests(cfg)}"
                )
                t0 = time.perf_counter()
                status = _train(cfg, root, dataset, features, run_dir, digest)
                t1 = time.perf_counter()
                per_seed[s], cached = _scores(root, dataset, run_dir, tdir / name / "eval", s, digest)
                t2 = time.perf_counter()
                runs[str(s)] = {
                    "run": str(run_dir),
                    "status": status,
                    "train_s": round(t1 - t0, 2),
                    "eval_s": round(t2 - t1, 2),
                    **per_seed[s],
                }
                bar.write(
                    f"[{name} seed{s}] {status} ({t1 - t0:.1f} s), "
                    + ("scores cached" if cached else f"scored ({t2 - t1:.1f} s)")
                )
                bar.update(1)
            report_rows[name] = {
                "overrides": list(tab.rows[name]),
                "policy_brains": row_cfg.policy.brains,
                "n": seeds,
                "metrics": aggregate(per_seed),
                "seeds": runs,
                **({"blind_brains": twins} if twins else {}),
            }
    preset_name = next(iter(cfgs.values())).preset
    title = f"{tab.title} ({dataset}, preset {preset_name}, {seeds} seed{'s' if seeds > 1 else ''})"
    md = format_table(title, tab.column, {k: v["metrics"] for k, v in report_rows.items()}, seeds)
    reference = next(iter(report_rows))  # the table's first row (brains: none)
    paired = paired_differences(report_rows, reference) if len(report_rows) > 1 else {}
    for name, per in paired.items():
        report_rows[name]["paired_vs_" + reference] = per
    if paired:
        md += format_paired(reference, paired, seeds)
    result = {
        "title": title,
        "table": table,
        "dataset": dataset,
        "root": str(root),
        "preset": preset,
        "features": features,
        "seeds": seeds,
        "shared_overrides": shared,
        "rows": report_rows,
    }
    write_json_atomic(tdir / "report.json", result, indent=1)
    (tdir / "report.md").write_text(md)
    return result


def register(sub) -> None:
    """Add ``ablate`` to the top-level subparsers."""
    p = sub.add_parser(
        "ablate",
        help="ablation tables (brains, SGCA layers, SGCA structure) over seeds",
        description="Train and score the rows of an ablation table over N seeds; "
        "report mean ± 95%% CI of TL NE OSR SR SPL on val_seen and val_unseen.",
    )
    p.add_argument("--table", required=True, help=f"one of {', '.join(TABLES)}")
    p.add_argument("--root", required=True, help="dataset root folder")
    p.add_argument("--dataset", default="R2R", help="annotation set (R2R, SYN, ...)")
    p.add_argument("--features", default=None, help="feature file name (default: the root's only one)")
    p.add_argument("--config", default="cpu", help="preset (tiny, cpu, paper) or a YAML file")
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 per row (train.seed)")
    p.add_argument("--rows", default=None, help="comma-separated subset of the table's rows (default: all)")
    p.add_argument("--out", required=True, help="output folder (runs under OUT/TABLE/ROW/seedS)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides applied to every row")
    p.set_defaults(func=_main)


def _main(args) -> int:
    for ov in args.overrides:
        if "=" not in ov:
            raise ConfigError(f"unexpected argument {ov!r}: overrides are key=value")
    run_ablation(
        args.table,
        Path(args.root),
        args.dataset,
        args.config,
        args.seeds,
        Path(args.out),
        args.rows,
        tuple(args.overrides),
        args.features,
        progress=not args.quiet,
    )
    out = Path(args.out) / args.table
    print((out / "report.md").read_text())
    print(f"report: {out / 'report.md'} and {out / 'report.json'}")
    return 0
