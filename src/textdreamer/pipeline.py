"""``textdreamer run``: the whole paper pipeline in one command, skipping finished stages.

world -> featurize (+ the instructions' tokens) -> labels -> LM pretrain -> brains + caches -> baseline
and ATD policies -> evaluation (-> zero-shot on R2R roots) -> figures -> ``DIR/report.md`` +
``DIR/report.json`` (textdreamer.report).

The stages are data: ``stages(...)`` lists each one's name, inputs (config sections and arguments),
outputs and work, a package function and its arguments (the sections of one Config, built once by
``load_config(preset, overrides, pipeline=True)``). A stage is skipped when its marker
``DIR/.stages/{name}.json`` records the same inputs digest and its outputs still exist; change the
preset or an override and the affected stages rerun. A stage's inputs also hold the digests of the
files its work reads (``Stage.reads``: annotations, captions, connectivity, the feature file, labels;
size and content hash, named relative to the dataset root or the run folder, :class:`FileDigests`),
so a changed file under the same root reruns the first stage that reads it and the ones after it, and
a moved ``run --out`` folder stays up to date. Side-by-side work (the two brains; baseline and
ATD) runs as spawned processes, a function and its picklable arguments each, logs in ``DIR/logs``.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import multiprocessing
import multiprocessing.connection
import os
import stat
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from tqdm import tqdm

from .config import Config, compatible, load_config
from .data.jsonio import write_json_atomic
from .data.root import DatasetRoot, default_work_dir
from .errors import ConfigError
from .eval.leaderboard import write_leaderboard
from .eval.scorer import score
from .policy_config import PolicyConfig
from .report import SPLITS, TABLE_METRICS, write_report
from .run_config import RunConfig

__all__ = ["SPLITS", "TABLE_METRICS", "Stage", "run_jobs", "run_pipeline", "stages", "zero_shot_table"]

WORLD_PRESET = {"tiny": "tiny", "cpu": "cpu", "paper": "large"}
BRAIN_KINDS = ("state", "imagination")
PIPELINE_KEYS = ("brains", "state_brain", "imagination_brain", "brain_cache")  # policy keys run sets itself
THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}


@dataclass
class Stage:
    """One pipeline step: ``run()`` does the work (it may return the ``extra`` dict its marker keeps
    for the report); ``outputs`` must exist afterwards."""

    name: str
    inputs: dict
    outputs: list[Path]
    run: Callable[[], dict | None]
    seconds: float = 0.0
    skipped: bool = False
    extra: dict = field(default_factory=dict)
    # the files its work reads, listed when the stage is checked (the world stage writes them first):
    # {label: a Path, a list of Paths (one digest) or a nested dict}; their digests become inputs["data"]
    reads: Callable[[], dict] | None = None
    # the fields of its inputs as the code before the data digests wrote them (absolute paths): a marker
    # of that code, without "data", is up to date when it holds these (it is trusted once, and upgraded)
    legacy: dict = field(default_factory=dict)
    pinned: str | None = None  # a skipped stage's digest: its marker's (an upgraded marker keeps the old one)

    def __post_init__(self):
        self.built_digest = self.digest()  # what the later stages' "after" lists hold

    def digest(self) -> str:
        return self.pinned or _digest(self.inputs)


def _digest(inputs) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ---- the files a stage reads ----------------------------------------------------------------------


class FileDigests:
    """Digests of the files the stages read: ``{size}:{sha256 of the content, 16 hex}`` (no mtime, no
    absolute path: a copied or moved file keeps its digest; None: absent), cached by (absolute path,
    size, mtime_ns) in ``cache_file`` so that checking an unchanged run hashes nothing (a file modified
    in the last 2 s is not cached: it may change again within its mtime's tick). Files are named
    relative to the first of ``bases`` ((prefix, folder): the dataset root, its work folder, the run
    folder) holding them."""

    def __init__(self, cache_file: Path, bases: list[tuple[str, Path]]):
        self.cache_file = cache_file
        self.bases = [(prefix, b.resolve()) for prefix, b in bases]
        try:
            self.cache = json.loads(cache_file.read_text()) if cache_file.is_file() else {}
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            self.cache = {}  # a damaged cache only costs hashing again
        if not isinstance(self.cache, dict):
            self.cache = {}
        self.dirty = False

    def name(self, path: Path) -> str:
        full = path.resolve()
        for prefix, base in self.bases:
            if full.is_relative_to(base):
                return prefix + full.relative_to(base).as_posix()
        return str(full)

    def file(self, path: Path) -> str | None:
        try:
            st = path.stat()
        except OSError:
            return None
        if not stat.S_ISREG(st.st_mode):
            return "not a file"
        key = str(path.resolve())
        hit = self.cache.get(key)
        if isinstance(hit, list) and len(hit) == 3 and hit[:2] == [st.st_size, st.st_mtime_ns]:
            return hit[2]
        h = hashlib.sha256()
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
        digest = f"{st.st_size}:{h.hexdigest()[:16]}"
        if time.time() - st.st_mtime > 2:
            self.cache[key], self.dirty = [st.st_size, st.st_mtime_ns, digest], True
        return digest

    def __call__(self, reads):
        """The digests of ``reads``: a Path's own; a list's one, over its files' names and digests (None
        when empty); a dict's, key by key."""
        if isinstance(reads, dict):
            return {k: self(v) for k, v in reads.items()}
        if isinstance(reads, Path):
            return self.file(reads)
        items = sorted((self.name(p), self.file(p)) for p in reads)
        return f"{len(items)} files {_digest(items)}" if items else None

    def save(self) -> None:
        if self.dirty:
            write_json_atomic(self.cache_file, self.cache)
            self.dirty = False


class RootFiles:
    """The files of a dataset root that the stages read (listed when asked: the world stage makes them)."""

    def __init__(self, p: Paths):
        self.p = p

    def _root(self) -> DatasetRoot | None:
        return DatasetRoot(self.p.root, self.p.work) if (self.p.root / "connectivity").is_dir() else None

    def connectivity(self) -> list[Path]:
        r = self._root()
        return [] if r is None else [r.path / "connectivity" / "scans.txt", *(r.graph_file(s) for s in r.scans)]

    def captions(self) -> list[Path]:
        r = self._root()
        return [] if r is None else [r.captions_file(s) for s in r.scans]

    def objects(self) -> Path:
        return self.p.root / "objects" / "REVERIE_BBoxes.json"

    def rooms(self) -> Path:
        return self.p.root / "rooms.json"

    def annotations(self, dataset: str, splits=("train", "val_seen", "val_unseen")) -> dict[str, Path]:
        r = self._root()
        if r is None:
            return {s: self.p.root / "annotations" / f"{dataset}_{s}.json" for s in splits}
        return {s: r.annotation_file(dataset, s) for s in splits}

    def labels(self, kind: str, splits) -> dict[str, Path]:
        return {s: self.p.work / "labels" / f"{kind}_{s}.jsonl" for s in splits}


# ---- side-by-side jobs: a job is a list of calls (a module-level function and its keyword arguments) --

Call = tuple[Callable, dict]


class _ExitStatus(ConfigError):
    """A called function returned a non-zero exit status (it has printed its own error)."""


def _call(fn: Callable, kwargs: dict) -> None:
    """Call ``fn(**kwargs)``; a non-zero int result (a CLI handler's exit status) is a failure."""
    rc = fn(**kwargs)
    if isinstance(rc, int) and not isinstance(rc, bool) and rc:
        raise _ExitStatus(f"{fn.__module__}.{fn.__qualname__} failed (exit {rc})")


def _job_main(calls: list[Call], log_path: str) -> None:
    """A spawned job: its stdout and stderr (file descriptors too) go to ``log_path``; exit 1 on an error,
    the error's one line last in the log."""
    log = open(log_path, "a", buffering=1)  # noqa: SIM115 (kept open until the process exits; the parent made it)
    os.dup2(log.fileno(), 1)
    os.dup2(log.fileno(), 2)
    sys.stdout = sys.stderr = log
    try:
        for fn, kwargs in calls:
            _call(fn, kwargs)
    except _ExitStatus:  # the function's own error is the log's last line
        log.flush()
        os._exit(1)
    except BaseException as e:  # noqa: BLE001 (the parent reads the log's last line)
        traceback.print_exc()
        print(f"{type(e).__name__}: {e}")
        log.flush()
        os._exit(1)
    log.flush()


def run_jobs(jobs: dict[str, list[Call]], log_dir: Path, width: int) -> None:
    """Run jobs side by side (``width`` at a time), each a spawned process running its calls one after
    the other, on one thread, with its output in ``log_dir/{job}.log``. A failure stops the other jobs
    and aborts with the failed log's last line. ``width`` 1 (or one job): in this process, in order."""
    if width <= 1 or len(jobs) == 1:
        for calls in jobs.values():
            for fn, kwargs in calls:
                _call(fn, kwargs)
        return
    log_dir.mkdir(parents=True, exist_ok=True)
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked torch threads or locks
    pending, running, failed = list(jobs.items()), {}, None
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)  # read by the children's torch when it loads
    try:
        while (pending or running) and failed is None:
            while pending and len(running) < width:
                name, calls = pending.pop(0)
                log = log_dir / f"{name}.log"
                log.write_text("")  # there from the start, even for a job stopped before its interpreter is up
                running[name] = ctx.Process(target=_job_main, args=(calls, str(log)))
                running[name].start()
            multiprocessing.connection.wait([p.sentinel for p in running.values()])
            for name, proc in list(running.items()):
                if proc.exitcode is not None:
                    del running[name]
                    if proc.exitcode:
                        failed = (name, proc.exitcode)
    finally:
        for proc in running.values():
            proc.terminate()
        for proc in running.values():
            proc.join()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    if failed:
        name, code = failed
        log = log_dir / f"{name}.log"
        lines = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
        raise ConfigError(f"stage job {name} failed (exit {code}; log {log}): {lines[-1] if lines else ''}")


def _run_stage(stage: Stage, marker_dir: Path, bar: tqdm, later: list[Stage], files: FileDigests | None = None) -> None:
    """Skip the stage when its marker says it finished with the same (or compatible) inputs; else run it.

    First the digests of the files it reads (``stage.reads``, by ``files``) join its inputs as "data".
    A skipped stage keeps its stored digest. Whenever a stage's final digest differs from the one it
    was built with (its data, compatible, or an earlier stage's digest changed in its ``after``), the
    ``after`` lists of the ``later`` stages are rewritten to it, so they (and the training directories'
    resume tags) match their markers as before."""
    try:
        if stage.reads is not None and files is not None:
            stage.inputs["data"] = files(stage.reads())
            files.save()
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
        except (UnicodeDecodeError, json.JSONDecodeError):
            done = {}
        if not isinstance(done, dict):
            done = {}
        same, upgrade = done.get("digest") == stage.digest(), False
        stored, now = done.get("inputs"), json.loads(json.dumps(stage.inputs, default=str))
        if not same and done.get("digest") and isinstance(stored, dict):
            if compatible(stored, now):
                stage.inputs, same = stored, True
            elif "data" in now and "data" not in stored and compatible(stored, _legacy_inputs(stage, now)):
                # a marker of the code before the data digests: trusted (the files are taken to be the ones it
                # ran on) and given the digests of today's files, so that a later change of them is seen
                same = upgrade = True
        if same:
            stage.pinned = done["digest"]  # the later stages' "after" and the training tags hold it
            stage.skipped, stage.seconds = True, float(done.get("seconds", 0.0))
            stage.extra = done.get("extra", {})
            if upgrade:
                write_json_atomic(marker, {**done, "inputs": now})
            bar.write(f"[{stage.name}] up to date, skipped")
            return
    bar.write(f"[{stage.name}] running")
    t0 = time.perf_counter()
    extra = stage.run()
    if extra is not None:  # what the report reads back from the marker when the stage is skipped
        stage.extra = extra
    stage.seconds = time.perf_counter() - t0
    missing = [str(p) for p in stage.outputs if not p.exists()]
    if missing:
        raise ConfigError(f"stage {stage.name} did not write {missing[0]}")
    write_json_atomic(
        marker, {"digest": stage.digest(), "seconds": stage.seconds, "inputs": stage.inputs, "extra": stage.extra}
    )


def _legacy_inputs(stage: Stage, now: dict) -> dict:
    """``now`` as the code before the data digests wrote a stage's inputs: no "data", ``stage.legacy``'s fields."""
    old = {k: v for k, v in now.items() if k != "data"}
    return {**old, **json.loads(json.dumps(stage.legacy, default=str))}


def _fresh_or_resume(run_dir: Path, digest: str, legacy: str | None = None) -> bool:
    """True (resume) when run_dir holds an interrupted run of the same stage inputs; a run of other
    inputs is moved aside to ``{run_dir}.old-{time}`` (kept, never deleted) and training starts fresh.
    ``legacy``: the digest that the code before the data digests wrote for the same inputs (no file
    digests): such a run is taken as the same, and its tag rewritten to ``digest``."""
    tag = run_dir.with_name(run_dir.name + ".inputs")
    held = tag.read_text().strip() if run_dir.exists() and tag.is_file() else None
    if held is not None and held in (digest, legacy):
        if held != digest:
            tag.write_text(digest)
        return (run_dir / "checkpoints.json").is_file() or (run_dir / "state.json").is_file()
    if run_dir.exists():
        run_dir.rename(run_dir.with_name(f"{run_dir.name}.old-{time.strftime('%Y%m%d-%H%M%S')}"))
    tag.parent.mkdir(parents=True, exist_ok=True)
    tag.write_text(digest)
    return False


# ---- the stages' work: package functions called with the Config's sections -------------------------


def make_world(root: Path, world) -> None:
    from .world.generate import generate_world

    generate_world(root, world, overwrite=True)


def featurize_captions(
    root: Path, features: Path, dataset: str | None = None, cfg: Config | None = None, inputs: dict | None = None
) -> None:
    """The root's work folder is shared by every run on it: a finished feature file is reused
    (featurize writes it atomically: present means complete) unless its tag ``{file}.inputs`` names
    other captions or connectivity than the stage's (``inputs["data"]["features"]``); a file without
    a tag (written before the tags) is taken as built from today's files. With ``cfg``, the
    instructions its policies read are encoded ahead too (:func:`encode_instructions`)."""
    from .data.featurize import featurize

    tag = features.with_name(features.name + ".inputs")
    want = _digest(inputs["data"]["features"]) if inputs and "data" in inputs else None
    stale = want is not None and features.is_file() and tag.is_file() and tag.read_text().strip() != want
    if stale:
        print(f"{features}: built from other captions or connectivity files; featurizing again")
    if stale or not features.is_file():
        stats = featurize(DatasetRoot(root), "captions")
        print(json.dumps(stats.to_dict()))
    if want is not None:
        tag.write_text(want)
    if cfg is not None:
        encode_instructions(root, dataset, cfg)


def encode_instructions(root: Path, dataset: str, cfg: Config) -> None:
    """Encode into the root's instruction store the instructions of the episodes ``cfg``'s policy runs
    train and validate on, in their order, so that no policy job spends its start encoding them (two
    jobs in parallel would each encode them). Only for ``policy.text_encoder=minilm``: the ``lm`` encoder
    is the brains' LM, trained later."""
    if cfg.policy.text_encoder != "minilm":
        return
    from .policy.instruction import instruction_cache, make_instruction_encoder
    from .train.policy_trainer import instruction_items, run_episodes

    droot = DatasetRoot(root)
    texts = instruction_cache(make_instruction_encoder("minilm", cfg.policy.text_max_len), droot.work)
    texts.add(instruction_items(*run_episodes(droot, dataset, cfg.train)), progress=True)
    print(json.dumps({"instructions": len(texts), "encoded": texts.encoded}))


def pretrain(root: Path, dataset: str, lm, out: Path, resume: bool = False) -> None:
    from .train.lm_trainer import pretrain_lm

    pretrain_lm(DatasetRoot(root), dataset, lm, out, resume=resume)


def lm_and_baseline(
    inputs: dict, root: Path, dataset: str, lm, lm_dir: Path, features: Path, cfg: Config, out: Path, log_dir: Path
) -> None:
    """run.fine_tune: the LM pretrains beside the baseline that both rows fine-tune later (the baseline
    needs no LM). Each side reruns only when its own inputs changed; an interrupted one resumes."""
    jobs = {}
    data = inputs.get("data") or {}  # each side's tag holds the digests of the files it reads
    lm_tag = _digest({"lm": inputs["lm"], "data": data.get("lm")})
    resume_lm = _fresh_or_resume(lm_dir, lm_tag, _digest(inputs["lm"]))  # an LM of other inputs is moved aside
    if not (lm_dir / "pretrain_metrics.json").is_file():  # finished LMs write it last
        jobs["lm"] = [(pretrain, dict(root=root, dataset=dataset, lm=lm, out=lm_dir, resume=resume_lm))]
    base = {k: inputs[k] for k in ("policy", "train")}
    resume = _fresh_or_resume(out, _digest({**base, "data": data.get("baseline")}), _digest(base))
    jobs["policy_baseline_pretrain"] = [
        (train_policy, dict(cfg=cfg, root=root, dataset=dataset, features=features, out=out, resume=resume))
    ]
    run_jobs(jobs, log_dir, cfg.run.jobs)


def collect(root: Path, dataset: str, inputs: dict | None = None) -> None:
    """Collect (or complete) both brains' labels of the dataset's splits. The labels folder is the root's,
    shared by the runs on it, and records are appended by key: with ``inputs["data"]`` (the files the
    labels of each split are made of) a split whose files changed since its labels were written (the
    tag ``labels/{dataset}.inputs``) has the dataset's records of that split dropped first; a folder
    without a tag (written before the tags) is taken as made from today's files."""
    from .brains.labels import collect_labels, default_splits, labels_path

    droot = DatasetRoot(root)
    splits = default_splits(droot, dataset)
    data = (inputs or {}).get("data")
    tag = droot.labels_dir() / f"{dataset}.inputs"
    if data is not None:
        want = {s: _digest({"shared": data["shared"], "split": data["splits"].get(s)}) for s in splits}
        held = _read_tag(tag)
        for s in splits:
            if held is not None and held.get(s) not in (None, want[s]):
                print(f"{tag.parent}: {dataset} {s} labels made from other files; collecting them again")
                for kind in BRAIN_KINDS:
                    _drop_records(labels_path(droot, kind, s), dataset)
    for kind in BRAIN_KINDS:
        print(json.dumps(collect_labels(droot, dataset, kind, splits)))
    if data is not None:
        write_json_atomic(tag, {**(_read_tag(tag) or {}), **want})


def _read_tag(tag: Path) -> dict | None:
    try:
        held = json.loads(tag.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return held if isinstance(held, dict) else None


def _drop_records(path: Path, dataset: str) -> None:
    """Rewrite a labels JSONL file without the records of ``dataset`` (and without a truncated last line)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines(keepends=True):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if not (isinstance(rec, dict) and rec.get("dataset") == dataset):
            keep.append(line if line.endswith("\n") else line + "\n")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(keep), encoding="utf-8")
    tmp.replace(path)


def train_brain(kind: str, root: Path, dataset: str, lm_dir: Path, features: Path, brain, out: Path, resume: bool):
    from .train.brain_trainer import train_brain as train

    meta = train(kind, DatasetRoot(root), dataset, lm_dir, brain, out, features=str(features), resume=resume)
    print(json.dumps({"out": str(out), "step": meta["step"], "best": meta["best"]}))


def fill_cache(brain_dir: Path, root: Path, dataset: str, run: RunConfig, draws: dict, pool: int = 0) -> None:
    """Encode ahead, into ``brain_dir/cache.h5``, the brain states of run.cache_splits; of the train
    split, the episodes the ATD row will draw (``draws``: its seed, iterations, batch_size,
    train_max_episodes). No cache is deleted: its keys carry the brain digest, so a resumed brain
    reuses its entries."""
    from .brains.cache import brain_cache_writer
    from .train.policy_trainer import drawn_episodes

    droot = DatasetRoot(root)

    def episodes(split: str) -> list:
        eps = droot.episodes(dataset, split)
        if split != "train":
            return eps
        eps = eps[: draws["train_max_episodes"]] if draws["train_max_episodes"] > 0 else eps
        return drawn_episodes(eps, draws["seed"], draws["iterations"], draws["batch_size"])

    with brain_cache_writer(brain_dir, droot, pool=pool) as cache:
        n = sum(
            cache.fill(episodes(s), k_hops=run.cache_hops, path_headings=run.cache_path_headings)
            for s in run.cache_splits
        )
        print(json.dumps({"brain": cache.brain.digest, "computed": n, "entries": len(cache)}))


def brains_and_caches(
    inputs: dict, root: Path, dataset: str, lm_dir: Path, features: Path, cfg: Config, brain_dirs: dict, log_dir: Path
) -> None:
    """Both brains side by side (run.jobs), each trained then cached; a brain of other inputs starts in
    a fresh directory (the old one is kept), an interrupted one of the same inputs resumes (a finished
    one, when only what is cached changed, is kept and its cache filled)."""
    jobs = {}
    data = inputs.get("data") or {}
    brain_inputs = {k: v for k, v in inputs.items() if k not in ("cache", "data")}
    for kind, d in brain_dirs.items():  # a brain's tag: its inputs and the files it reads (not the cache's)
        tag = _digest({**brain_inputs, "kind": kind, "data": data.get(kind)})
        resume = _fresh_or_resume(d, tag, _digest({**brain_inputs, "kind": kind}))
        jobs[f"brain_{kind}"] = [
            (
                train_brain,
                dict(
                    kind=kind,
                    root=root,
                    dataset=dataset,
                    lm_dir=lm_dir,
                    features=features,
                    brain=cfg.brain,
                    out=d,
                    resume=resume,
                ),
            ),
            (
                fill_cache,
                dict(
                    brain_dir=d,
                    root=root,
                    dataset=dataset,
                    run=cfg.run,
                    draws=inputs["cache"]["draws"],
                    pool=cfg.policy.cache_pool,
                ),
            ),
        ]
    run_jobs(jobs, log_dir, cfg.run.jobs)


def train_policy(cfg: Config, root: Path, dataset: str, features: Path, out: Path, resume: bool) -> None:
    from .train import distributed
    from .train.policy_trainer import PolicyTrainer

    if not resume and (out / "run.json").is_file() and not (out / "checkpoints.json").is_file():
        # started but stopped before its first checkpoint (e.g. beside a job that failed): nothing to resume
        out.rename(out.with_name(f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"))
    try:
        res = PolicyTrainer(cfg, root, dataset, out, features=str(features), progress=False).run(resume=resume)
    finally:
        distributed.cleanup()
    print(json.dumps({"out": str(out), "iteration": res["iteration"], "best": res["best"]}))


def atd_config(cfg: Config, brain_dirs: dict[str, Path]) -> Config:
    """The ATD row's config: the baseline's with both brains (each with its own cache.h5)."""
    atd = copy.deepcopy(cfg)
    atd.policy.brains = "both"
    atd.policy.state_brain, atd.policy.imagination_brain = str(brain_dirs["state"]), str(brain_dirs["imagination"])
    atd.policy.validate()
    return atd


def fine_tune_config(cfg: Config, source: Path, iterations: int) -> Config:
    """The train section of a fine-tune of the run ``source``: ``iterations`` more, no BC-only warm-up
    (the source had it), a tenth of them of learning-rate warm-up; the rest as the source's (the loop
    validates at the last iteration whatever ``train.val_every``)."""
    ft = copy.deepcopy(cfg)
    t = ft.train
    t.init_from, t.iterations, t.bc_warmup_iters, t.warmup_iters = str(source), iterations, 0, iterations // 10
    t.validate()
    return ft


def train_policies(
    inputs: dict,
    root: Path,
    dataset: str,
    features: Path,
    cfg: Config,
    brain_dirs: dict,
    policy_dirs: dict,
    log_dir: Path,
    source: Path | None = None,
) -> None:
    """Baseline and ATD side by side: the same encoder, features, iterations and seed; with ``source``
    (run.fine_tune), each fine-tunes that trained baseline run for run.fine_tune iterations."""
    if source is not None:
        cfg = fine_tune_config(cfg, source, cfg.run.fine_tune)
    atd = atd_config(cfg, brain_dirs)
    atd_inputs = {**inputs, "atd": {k: getattr(atd.policy, k) for k in PIPELINE_KEYS}}
    jobs = {}
    for label, c, tagged in (("baseline", cfg, inputs), ("ATD", atd, atd_inputs)):
        d = policy_dirs[label]
        resume = _fresh_or_resume(d, _digest(tagged), _digest({k: v for k, v in tagged.items() if k != "data"}))
        jobs[f"policy_{label.lower()}"] = [
            (train_policy, dict(cfg=c, root=root, dataset=dataset, features=features, out=d, resume=resume))
        ]
    run_jobs(jobs, log_dir, cfg.run.jobs)


def evaluate(root: Path, dataset: str, agents: dict[str, str], out_dir: Path, seed: int) -> dict:
    return {"table": _evaluate(root, dataset, agents, out_dir, seed)}


def zero_shot(root: Path, agents: dict[str, str], out_dir: Path, seed: int, run: RunConfig) -> dict:
    return {"zero_shot": zero_shot_table(root, agents, out_dir, seed, run.zero_shot, run.r4r_paths)}


# ---- the stages as data ------------------------------------------------------------------------------


@dataclass
class Paths:
    """Where the stages read and write, under ``out`` (and the dataset root's work folder)."""

    out: Path
    root: Path
    features: Path
    lm: Path
    work: Path
    brains: dict[str, Path]
    policies: dict[str, Path]  # the compared rows
    pretrained: Path | None = None  # run.fine_tune: the baseline both rows start from

    @classmethod
    def of(cls, out: Path, root: Path, fine_tune: bool = False) -> Paths:
        work = default_work_dir(root) if root.exists() else root
        pol = out / "policy"
        rows = {"baseline": pol / "baseline_ft", "ATD": pol / "atd_ft"} if fine_tune else {}
        return cls(
            out,
            root,
            work / "features" / "captions.hdf5",
            out / "lm",
            work,
            {k: out / "brains" / k for k in BRAIN_KINDS},
            rows or {"baseline": pol / "baseline", "ATD": pol / "atd"},
            pol / "baseline" if fine_tune else None,
        )


def agents_of(p: Paths) -> dict[str, str]:
    return {
        "random": "random",
        "greedy": "greedy",
        "baseline": str(p.policies["baseline"]),
        "ATD": str(p.policies["ATD"]),
        "shortest": "shortest",
    }


def stages(cfg: Config, p: Paths, dataset: str, seed: int, world: bool) -> list[Stage]:
    """The pipeline's stages in order. Each one's inputs end with ``after``: the digests of the stages
    before it, so that a change reruns its stage and every later one; and, when it is checked, "data":
    the digests of the files it reads (``reads``). No input holds an absolute path under ``p.out``."""
    out: list[Stage] = []
    files = RootFiles(p)

    def add(name: str, inputs: dict, outputs: list[Path], fn: Callable, /, reads=None, legacy=None, **kwargs) -> None:
        if name != "world":
            inputs["after"] = [st.digest() for st in out]
        if "inputs" in kwargs:
            kwargs["inputs"] = inputs  # the same dict: a rewritten "after" and the data reach the training tags
        out.append(Stage(name, inputs, outputs, partial(fn, **kwargs), reads=reads, legacy=legacy or {}))

    def where(path: Path) -> str:
        """A path as the inputs name it: relative to the run folder when under it (a moved run stays up to date)."""
        full, top = path.resolve(), p.out.resolve()
        return f"out:{full.relative_to(top).as_posix()}" if full.is_relative_to(top) else str(path)

    from .brain_config import TOKENIZER_MODEL  # read at each call (tests change it)

    d = cfg.to_dict()
    if cfg.lm.encoder == "t5":  # an LM stored with the tokenizer of older code is retrained, not reused
        d["lm"] = {**d["lm"], "tokenizer": TOKENIZER_MODEL}
    base = copy.deepcopy(cfg)
    base.train.seed = seed
    val_splits = list(base.train.val_splits)
    policy_splits = ("train", *val_splits)
    shared = lambda: {"connectivity": files.connectivity(), "captions": files.captions()}  # noqa: E731
    instructions = (lambda: files.annotations(dataset, policy_splits)) if base.policy.text_encoder == "minilm" else dict

    def policy_reads() -> dict:  # what a policy run reads of the root (the brains and the LM: their stages')
        return {
            "features": p.features,
            "connectivity": files.connectivity(),
            **files.annotations(dataset, policy_splits),
        }

    if world:
        world_preset = WORLD_PRESET.get(cfg.preset, cfg.preset)
        add(
            "world",
            {"world": d["world"], "preset": world_preset, "seed": seed},
            [p.root / "connectivity" / "scans.txt"],
            make_world,
            root=p.root,
            world=dataclasses.replace(cfg.world, seed=seed),
        )
    add(
        "featurize",
        {"root": where(p.root), "source": "captions"},
        [p.features],
        featurize_captions,
        reads=lambda: {"features": shared(), "instructions": instructions()},
        legacy={"root": str(p.root)},
        inputs=None,
        root=p.root,
        features=p.features,
        dataset=dataset,
        cfg=base,
    )
    policy_inputs = {"policy": dataclasses.asdict(base.policy), "train": dataclasses.asdict(base.train)}
    # ---- stage 1: labels (the LM's corpus holds their train texts: lm.corpus_labels), the embedded LM
    # (beside the baseline with run.fine_tune), both brains, caches
    add(
        "labels",
        {"dataset": dataset},
        [p.work / "labels"],
        collect,
        reads=lambda: {
            "shared": {**shared(), "objects": files.objects(), "rooms": files.rooms()},
            "splits": files.annotations(dataset),
        },
        inputs=None,
        root=p.root,
        dataset=dataset,
    )
    lm_reads = lambda: {  # noqa: E731 (the LM's corpus: train instructions, captions, both brains' train labels)
        "captions": files.captions(),
        "instructions": files.annotations(dataset, ("train",)),
        **{k: files.labels(k, ("train",)) for k in BRAIN_KINDS},
    }
    if p.pretrained is None:
        add(
            "lm pretrain",
            {"lm": d["lm"]},
            [p.lm / "pretrain_metrics.json"],
            pretrain,
            reads=lambda: {"lm": lm_reads()},
            root=p.root,
            dataset=dataset,
            lm=cfg.lm,
            out=p.lm,
        )
    else:
        add(
            "lm pretrain + baseline",
            {"lm": d["lm"], **policy_inputs},
            [p.lm / "pretrain_metrics.json", p.pretrained / "checkpoints.json"],
            lm_and_baseline,
            reads=lambda: {"lm": lm_reads(), "baseline": policy_reads()},
            inputs=None,
            root=p.root,
            dataset=dataset,
            lm=cfg.lm,
            lm_dir=p.lm,
            features=p.features,
            cfg=base,
            out=p.pretrained,
            log_dir=p.out / "logs",
        )
    rc = cfg.run
    cache = {
        "keys": "text",  # entries keyed by instruction text (brains.cache.Query.key): older caches are refilled
        "hops": rc.cache_hops,
        "splits": rc.cache_splits,
        "path_headings": rc.cache_path_headings,
        "pool": cfg.policy.cache_pool,
        "draws": {  # the train episodes the ATD row draws (fine-tune or from scratch)
            "seed": seed,
            "iterations": rc.fine_tune or base.train.iterations,
            "batch_size": base.train.batch_size,
            "train_max_episodes": base.train.train_max_episodes,
        },
    }
    brain_splits = ("train", cfg.brain.val_split)
    add(
        "brains + cache",
        {"brain": d["brain"], "cache": cache},
        [f for b in p.brains.values() for f in (b / "state.json", b / "cache.h5")],
        brains_and_caches,
        reads=lambda: {
            **{k: {"features": p.features, **files.labels(k, brain_splits)} for k in BRAIN_KINDS},
            "cache": {"connectivity": files.connectivity(), **files.annotations(dataset, tuple(rc.cache_splits))},
        },
        inputs=None,
        root=p.root,
        dataset=dataset,
        lm_dir=p.lm,
        features=p.features,
        cfg=cfg,
        brain_dirs=p.brains,
        log_dir=p.out / "logs",
    )
    # ---- stage 2: baseline and ATD policies (with run.fine_tune: both fine-tune the pretrained baseline)
    add(
        "policies" if p.pretrained is None else "fine-tune",
        {**policy_inputs, **({} if p.pretrained is None else {"fine_tune": rc.fine_tune})},
        [q / "checkpoints.json" for q in p.policies.values()],
        train_policies,
        reads=policy_reads,
        inputs=None,
        root=p.root,
        dataset=dataset,
        features=p.features,
        cfg=base,
        brain_dirs=p.brains,
        policy_dirs=p.policies,
        log_dir=p.out / "logs",
        source=p.pretrained,
    )
    agents = agents_of(p)
    named = {k: where(Path(v)) if k in p.policies else v for k, v in agents.items()}  # (relative to the run)
    add(
        "evaluate",
        {"agents": named, "seed": seed},
        [p.out / "eval"],
        evaluate,
        reads=lambda: {**shared(), **files.annotations(dataset, SPLITS)},
        legacy={"agents": agents},
        root=p.root,
        dataset=dataset,
        agents=agents,
        out_dir=p.out / "eval",
        seed=seed,
    )
    if dataset == "R2R" and rc.zero_shot:
        zs_agents = {k: v for k, v in agents.items() if k != "greedy"}
        zs_named = {k: v for k, v in named.items() if k != "greedy"}
        add(
            "zero-shot",
            {"agents": zs_named, "datasets": rc.zero_shot, "r4r_paths": rc.r4r_paths, "seed": seed},
            [p.out / "zero_shot"],
            zero_shot,
            reads=lambda: {  # REVERIE's own split and boxes; R4R joins R2R's val_unseen paths
                **shared(),
                "objects": files.objects(),
                **{ds: files.annotations("R2R" if ds == "R4R" else ds, ("val_unseen",)) for ds in rc.zero_shot},
            },
            legacy={"agents": zs_agents},
            root=p.root,
            agents=zs_agents,
            out_dir=p.out / "zero_shot",
            seed=seed,
            run=rc,
        )
    if rc.figures:
        add(
            "figures",
            {},
            [p.out / "figures"],
            _figures,
            fig_dir=p.out / "figures",
            root=p.root,
            dataset=dataset,
            policy_dirs=p.policies,
        )
    return out


def run_pipeline(
    out: Path,
    preset: str = "cpu",
    root: Path | None = None,
    dataset: str | None = None,
    seed: int = 0,
    overrides: tuple[str, ...] = (),
) -> dict:
    """Build and run the stages; write the report; return the report dict."""
    cfg = load_config(preset, overrides, pipeline=True)
    for key in PIPELINE_KEYS:  # the pipeline trains the brains and sets these itself for the ATD row
        if getattr(cfg.policy, key) != getattr(PolicyConfig, key):  # (an override, bare key or YAML preset)
            raise ConfigError(
                f"config key policy.{key}: textdreamer run sets policy.{key} itself "
                "(baseline: none; ATD: both, with the brains it trains)"
            )
    if root is not None and not root.is_dir():
        raise ConfigError(f"{root}: dataset root not found (--root)")
    world = root is None
    if world:
        if dataset not in (None, "SYN"):
            raise ConfigError(f"--dataset {dataset} needs --root (only SYN is generated)")
        dataset, root = "SYN", out / "world"
    else:
        dataset = dataset or "R2R"
    out.mkdir(parents=True, exist_ok=True)
    paths = Paths.of(out, root, fine_tune=cfg.run.fine_tune > 0)
    todo = stages(cfg, paths, dataset, seed, world)
    files = FileDigests(out / ".stages" / "files.digests", [("", paths.root), ("work:", paths.work), ("out:", out)])
    bar = tqdm(todo, desc="textdreamer run", unit="stage")
    for i, stage in enumerate(bar):
        bar.set_postfix_str(stage.name)
        _run_stage(stage, out / ".stages", bar, todo[i + 1 :], files)
    extra = {k: v for st in todo for k, v in st.extra.items()}
    return write_report(
        out,
        title=f"textdreamer run: {dataset} (preset {cfg.preset}, seed {seed})",
        dataset=dataset,
        root=root,
        preset=cfg.preset,
        seed=seed,
        table=extra["table"],
        zero_shot=extra.get("zero_shot") if any(st.name == "zero-shot" for st in todo) else None,
        stages=todo,
        policy_dirs=paths.policies,
        brain_dirs=paths.brains,
        lm_dir=paths.lm,
    )


def zero_shot_table(
    root: Path, agents: dict[str, str], out_dir: Path, seed: int, datasets: list[str], r4r_paths: int
) -> dict:
    """Supplementary Table 1: the R2R-trained agents on other datasets' val_unseen, zero-shot.

    REVERIE (success: the target object visible from the final viewpoint) and R4R (joined R2R paths,
    generated here as ``data make-r4r`` does, with at most ``r4r_paths`` paths, seeded; scored with
    nDTW, sDTW, CLS as well). Returns {dataset: {label: summary}}; leaderboard files under
    ``out_dir/{dataset}/``.
    """
    from .data.r4r import make_r4r

    out: dict[str, dict] = {}
    for ds in datasets:  # (run.zero_shot is checked when the config loads: REVERIE, R4R)
        if ds == "R4R":
            make_r4r(DatasetRoot(root), ["val_unseen"], seed=seed, max_paths=r4r_paths or None)
        table = _evaluate(root, ds, agents, out_dir / ds, seed, splits=("val_unseen",))
        out[ds] = {label: per_split["val_unseen"] for label, per_split in table.items()}
    return out


def _evaluate(
    root_dir: Path,
    dataset: str,
    agents: dict[str, str],
    out_dir: Path,
    seed: int,
    progress: bool = True,
    splits: tuple[str, ...] = SPLITS,
) -> dict:
    """Run each agent on ``splits`` (default val_seen and val_unseen); {label: {split: summary}}. A
    trained policy whose best checkpoint holds the greedy trajectories of its own validation on a whole
    split (``best_N/predictions``, what ``eval --agent`` would decode again) is scored on those."""
    from .agents.base import run_agent
    from .agents.registry import make_agent

    root = DatasetRoot(root_dir)
    table: dict[str, dict[str, dict]] = {}
    for label, agent_name in agents.items():
        agent = None
        for split in splits:
            episodes = root.episodes(dataset, split)
            trajs = validated_trajectories(agent_name, split, episodes)
            if trajs is None:
                agent = agent or make_agent(agent_name, root, seed=seed)
                trajs = run_agent(agent, root, episodes, desc=f"eval {label} {dataset} {split}", progress=progress)
            write_leaderboard(out_dir / f"{label}_{split}.json", trajs)
            summary, _ = score(root, dataset, split, {i: [s[0] for s in t] for i, t in trajs.items()})
            table.setdefault(label, {})[split] = summary
    return table


def validated_trajectories(agent: str, split: str, episodes: list) -> dict | None:
    """The trajectories on ``split`` stored with the best checkpoint of the policy run ``agent``
    (``ckpt/best_N/predictions/{split}.json``), when they cover exactly ``episodes``; else None."""
    from .agents.policy import resolve_checkpoint
    from .eval.leaderboard import read_leaderboard
    from .train.policy_trainer import PREDICTIONS

    if not (Path(agent) / "checkpoints.json").is_file():
        return None
    stored = resolve_checkpoint(agent) / PREDICTIONS / f"{split}.json"
    if not stored.is_file():
        return None
    trajs = read_leaderboard(stored)
    return trajs if list(trajs) == [ep.instr_id for ep in episodes] else None


def _figures(fig_dir: Path, root: Path, dataset: str, policy_dirs: dict[str, Path]) -> None:
    """Fig. 4 (SR/SPL over iterations, baseline vs ATD), Fig. 3 (SGCA attention at the first decision steps
    of the first val_unseen episode) and that episode's trajectory with the per-step state and
    imagination texts beside their labels; viewer.html steps through the first three val_unseen episodes."""
    from .viz.episode import plot_episode
    from .viz.figures import attention_maps, plot_attention, plot_curves

    fig_dir.mkdir(parents=True, exist_ok=True)
    plot_curves(
        [policy_dirs[k] for k in policy_dirs], "val_unseen", fig_dir / "curves_val_unseen.png", labels=list(policy_dirs)
    )
    droot = DatasetRoot(root)
    episode = droot.episodes(dataset, "val_unseen")[0]
    plot_attention(
        attention_maps(policy_dirs["ATD"], droot, dataset, "val_unseen", episode.instr_id),
        fig_dir / "sgca_attention.png",
    )
    plot_episode(droot, dataset, "val_unseen", policy_dirs["ATD"], episode.instr_id, fig_dir / "episode_atd.png")
    from .viz.viewer import view_episodes, write_viewer  # the same episode and the next two, to step through

    write_viewer(view_episodes(policy_dirs["ATD"], droot, dataset, "val_unseen"), fig_dir / "viewer.html")


def register(sub) -> None:
    """Add ``run`` to the top-level subparsers."""
    import argparse

    p = sub.add_parser(
        "run",
        help="the whole pipeline: world, features, brains, policies, evaluation, report",
        description="Run the paper pipeline end to end, skipping stages whose outputs exist for the same config.",
    )
    p.add_argument("--root", default=None, help="dataset root (default: generate the SYN world under --out)")
    p.add_argument("--dataset", default=None, help="SYN (default without --root) or R2R")
    p.add_argument(
        "--config",
        default="cpu",
        help="preset (tiny, cpu, paper; with configs/run/PRESET.yaml's budgets) or a YAML file",
    )
    p.add_argument("--preset", dest="config", help=argparse.SUPPRESS)  # deprecated spelling of --config
    p.add_argument("--out", default="runs/main", help="output folder (report.md, report.json, stages)")
    p.add_argument("--seed", type=int, default=0, help="seed of the world and of every stage")
    p.add_argument("overrides", nargs="*", help="config overrides section.key=value")
    p.set_defaults(func=_main)


def _main(args) -> int:
    result = run_pipeline(
        Path(args.out),
        args.config,
        Path(args.root) if args.root else None,
        args.dataset,
        args.seed,
        tuple(args.overrides),
    )
    print((Path(args.out) / "report.md").read_text())
    print(f"report: {Path(args.out) / 'report.md'} and {Path(args.out) / 'report.json'}")
    return 0 if result else 1
