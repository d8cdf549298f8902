"""``textdreamer run`` skip logic on the tiny preset with stand-in stage work: a changed override reruns
exactly its stage and the ones after it, a deleted output reruns its stage alone, a key no stage
depends on reruns nothing. The stages' inputs, digests, markers and the report are the pipeline's
own; only each stage's ``run`` is replaced by one that records its name and writes the stage's
outputs (the real stages end to end: tests/test_pipeline.py)."""

from __future__ import annotations

import json
import shutil

import pytest

from textdreamer import pipeline
from textdreamer.cli import main

LM = "lm pretrain + baseline"  # run.fine_tune (tiny: 4): the LM pretrains beside the baseline both rows fine-tune
STAGES = ("world", "featurize", "labels", LM, "brains + cache", "fine-tune", "evaluate", "figures")
ROOT_STAGES = (*STAGES[1:-1], "zero-shot", "figures")  # on an R2R root (--root): no world, the zero-shot rows
LM_METRICS = {"heldout_loss": 1.0, "unigram_baseline": 2.0, "steps": 1}
TABLE = {"shortest": {s: {m: 0.0 for m in pipeline.TABLE_METRICS} for s in pipeline.SPLITS}}
CAPTIONS = "captions/langnav/r2r_blip_DETR_vis2text"
# what the stand-in world stage writes besides its output: one scan's files, as the stages' reads list them
WORLD_FILES = {
    "connectivity/s1_connectivity.json": "[]",
    f"{CAPTIONS}/s1.json.gz": "{}",
    **{f"annotations/SYN_{s}.json": "[]" for s in ("train", "val_seen", "val_unseen")},
}


@pytest.fixture
def ran(monkeypatch) -> list[str]:
    """The names of the stages whose work ran, in order (each stage's run writes its outputs)."""
    names: list[str] = []
    built = pipeline.Stage.__post_init__

    def post_init(stage):
        built(stage)

        def fake_run():
            names.append(stage.name)
            if stage.name == "world":
                root = stage.outputs[0].parents[1]
                for rel, text in WORLD_FILES.items():
                    (root / rel).parent.mkdir(parents=True, exist_ok=True)
                    (root / rel).write_text(text)
            for p in stage.outputs:
                if p.suffix:  # a file: JSON ones hold an object (the report reads state.json and the LM metrics)
                    p.parent.mkdir(parents=True, exist_ok=True)
                    p.write_text(
                        json.dumps(LM_METRICS if p.name == "pretrain_metrics.json" else {})
                        if p.suffix == ".json"
                        else ""
                    )
                else:
                    p.mkdir(parents=True, exist_ok=True)
                if p.name == "checkpoints.json":
                    (p.parent / "metrics.jsonl").write_text("")  # a policy run's log (the step cost reads it)
            if stage.name == "evaluate":
                stage.extra = {"table": TABLE}
            if stage.name == "world":
                stage.outputs[0].write_text("s1\n")

        stage.run = fake_run

    monkeypatch.setattr(pipeline.Stage, "__post_init__", post_init)
    return names


def run(out, ran: list[str], *overrides: str, root=None) -> tuple[list[str], dict]:
    """Run the pipeline (on the generated world, or on ``root``); (the stages that ran, the stages'
    statuses from report.json)."""
    ran.clear()
    where = ["--root", str(root)] if root else []
    assert main(["run", "--config", "tiny", "--out", str(out), *where, *overrides]) == 0
    report = json.loads((out / "report.json").read_text())
    stages = ROOT_STAGES if root else STAGES
    assert tuple(report["stages"]) == stages and report["table"] == TABLE
    status = {name: "skipped" if s["skipped"] else "ran" for name, s in report["stages"].items()}
    assert [n for n in stages if status[n] == "ran"] == ran  # the report says what ran
    md = (out / "report.md").read_text()
    assert all(
        f"| {n} |" in md and ("| skipped (up to date) |" in md) == ("skipped" in status.values()) for n in stages
    )
    return list(ran), status


def test_first_run_runs_everything_and_a_rerun_nothing(tmp_path, ran):
    out = tmp_path / "run"
    assert run(out, ran)[0] == list(STAGES)
    assert run(out, ran)[0] == []
    markers = {p.stem for p in (out / ".stages").glob("*.json")}
    assert markers == set(STAGES)


@pytest.mark.parametrize(
    "first, second, rerun_from",
    [
        ([], ["world.train_houses=4"], "world"),
        ([], ["lm.seed=1"], LM),
        (["lm.lr=0.002"], ["lm.lr=0.003"], LM),  # a changed override, not only a new one
        ([], ["lm.steps=7"], LM),
        ([], ["brain.lr=0.002"], "brains + cache"),
        ([], ["run.cache_hops=2"], "brains + cache"),
        (["train.lr=0.002"], ["train.lr=0.003"], LM),  # the pretrained baseline's too
        ([], ["policy.dropout=0.2"], LM),
        ([], ["train.iterations=5"], LM),
        (["train.lr=0.002"], [], LM),  # dropping an override is a change too
        ([], ["run.fine_tune=5"], "brains + cache"),  # the train episodes cached ahead: those the ATD row draws
    ],
    ids=lambda v: ",".join(v) or "none" if isinstance(v, list) else v,
)
def test_changed_override_reruns_its_stage_and_the_later_ones(tmp_path, ran, first, second, rerun_from):
    out = tmp_path / "run"
    assert run(out, ran, *first)[0] == list(STAGES)
    done, status = run(out, ran, *second)
    i = STAGES.index(rerun_from)
    assert done == list(STAGES[i:]), status
    assert all(status[n] == "skipped" for n in STAGES[:i]) and all(status[n] == "ran" for n in STAGES[i:])
    assert run(out, ran, *second)[0] == []  # the markers now hold the new inputs
    assert run(out, ran, *first)[0] == list(STAGES[i:])  # and going back is a change again


def test_an_lm_of_another_tokenizer_model_is_retrained(tmp_path, ran, monkeypatch):
    """The LM stage's inputs name the tokenizer model (BPE since the Unigram trainer spelled SYN's words
    letter by letter): a run whose LM was trained with another reruns the LM and every later stage."""
    from textdreamer import brain_config

    out = tmp_path / "run"
    with monkeypatch.context() as older:
        older.setattr(brain_config, "TOKENIZER_MODEL", "unigram")
        assert run(out, ran)[0] == list(STAGES)
    assert brain_config.TOKENIZER_MODEL == "bpe"
    assert run(out, ran)[0] == list(STAGES[STAGES.index(LM) :])
    assert run(out, ran, "lm.encoder=minilm")[0] == list(STAGES[STAGES.index(LM) :])
    monkeypatch.setattr(brain_config, "TOKENIZER_MODEL", "unigram")  # MiniLM's own WordPiece: no tokenizer is trained
    assert run(out, ran, "lm.encoder=minilm")[0] == []


def test_key_no_stage_depends_on_reruns_nothing(tmp_path, ran):
    out = tmp_path / "run"
    run(out, ran, "run.jobs=2")
    assert run(out, ran, "run.jobs=1")[0] == []  # how many stages run side by side changes no result


@pytest.mark.parametrize(
    "output, stage",
    [
        ("world/connectivity/scans.txt", "world"),
        ("world/features/captions.hdf5", "featurize"),
        ("lm/pretrain_metrics.json", LM),
        ("policy/baseline/checkpoints.json", LM),
        ("world/labels", "labels"),
        ("brains/imagination/cache.h5", "brains + cache"),
        ("policy/atd_ft/checkpoints.json", "fine-tune"),
        ("eval", "evaluate"),
        ("figures", "figures"),
    ],
)
def test_deleted_output_reruns_its_stage_alone(tmp_path, ran, output, stage):
    out = tmp_path / "run"
    run(out, ran)
    path = out / output
    shutil.rmtree(path) if path.is_dir() else path.unlink()
    done, status = run(out, ran)
    # its inputs did not change, so neither did its digest: the later stages stay up to date
    assert done == [stage] and path.exists(), status
    assert run(out, ran)[0] == []


def test_deprecated_preset_flag_still_works(tmp_path, ran):
    """``run --preset`` is the hidden old spelling of ``--config``: the same run, up to date."""
    out = tmp_path / "run"
    run(out, ran)
    ran.clear()
    assert main(["run", "--preset", "tiny", "--out", str(out)]) == 0 and ran == []


@pytest.mark.parametrize(
    "old, new",
    [
        ("run.lm_steps=7", "lm.steps"),
        ("run.brain_steps=7", "brain.steps"),
        ("run.policy_iterations=7", "train.iterations"),
        ("policy_iterations=7", "train.iterations"),
        ("run.policy_val_points=3", "train.val_every"),
    ],
)
def test_removed_budget_keys_name_the_one_to_use(tmp_path, capsys, old, new):
    """A budget has one name: the removed run.* duplicates stop with one line naming the key to set."""
    out = tmp_path / "run"
    assert main(["run", "--config", "tiny", "--out", str(out), old]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"set {new} instead" in err, err
    assert not out.exists()


def test_run_presets_set_the_budgets_in_their_sections():
    """``configs/run/cpu.yaml`` cuts make run's budgets through the lm, brain and train sections, for
    ``textdreamer run`` alone: ``policy train --config cpu`` keeps the cpu presets' lengths."""
    from textdreamer.config import load_config

    run_cfg, plain = load_config("cpu", pipeline=True), load_config("cpu")
    budgets = (run_cfg.lm.steps, run_cfg.brain.steps, run_cfg.train.iterations, run_cfg.train.val_every)
    assert (*budgets, run_cfg.run.fine_tune) == (180, 240, 200, 50, 50)
    assert (plain.lm.steps, plain.brain.steps, plain.train.iterations) == (1500, 1500, 800)
    assert (run_cfg.train.bc_weight, plain.train.bc_weight) == (1.0, 0.2)  # make run's short budget: BC at full weight
    assert run_cfg.run == plain.run  # the run section is the same for every command
    assert load_config("cpu", ["lm.steps=7"], pipeline=True).lm.steps == 7  # an override still wins


def test_a_failed_side_by_side_job_stops_the_other_and_names_its_log(tmp_path):
    """run_jobs spawns a function and its arguments per job (no CLI strings); a failure terminates the
    other job and aborts with the failed job's log and last line."""
    import multiprocessing.connection
    import time

    from textdreamer.errors import ConfigError

    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"stage job bad failed .*bad\.log.*unknown preset 'nope'"):
        pipeline.run_jobs(
            {
                "slow": [(multiprocessing.connection.wait, {"object_list": [], "timeout": 900})],
                "bad": [(main, {"argv": ["run", "--config", "nope"]})],
            },
            tmp_path / "logs",
            2,
        )
    # terminated, not awaited (the wait runs in the job's own process, gone with it): far below its 900 s
    # even when the bad job's imports are slow (under a full suite on a loaded 2-core machine they took
    # more than the 15 s, then the 60 s, allowed before)
    assert time.perf_counter() - t0 < 450 and (tmp_path / "logs" / "slow.log").is_file()


def test_without_fine_tune_the_rows_train_from_scratch_after_the_lm(tmp_path, ran):
    """run.fine_tune=0: the LM stage alone, then baseline and ATD side by side from scratch."""
    global STAGES
    saved = STAGES
    STAGES = ("world", "featurize", "labels", "lm pretrain", "brains + cache", "policies", "evaluate", "figures")
    try:
        assert run(tmp_path / "run", ran, "run.fine_tune=0")[0] == list(STAGES)
    finally:
        STAGES = saved


def test_lm_and_baseline_rerun_only_their_own_side(tmp_path, monkeypatch):
    """The stage's two jobs: an LM of the same lm inputs is kept when only the policy changed."""
    from textdreamer.config import load_config

    calls = _fake_lm_and_policy(monkeypatch)
    cfg = load_config("tiny", ["run.jobs=1"], pipeline=True)

    def stage(inputs):
        pipeline.lm_and_baseline(
            inputs,
            tmp_path,
            "SYN",
            cfg.lm,
            tmp_path / "lm",
            tmp_path / "f.h5",
            cfg,
            tmp_path / "pre",
            tmp_path / "logs",
        )

    stage({"lm": {"steps": 1}, "policy": {}, "train": {"lr": 1}})
    stage({"lm": {"steps": 1}, "policy": {}, "train": {"lr": 2}})  # only the policy changed
    stage({"lm": {"steps": 2}, "policy": {}, "train": {"lr": 2}})  # only the LM changed: the same run resumes
    assert calls == ["lm", "policy resume=False", "policy resume=False", "lm", "policy resume=True"]
    assert any(p.name.startswith("pre.old-") for p in tmp_path.iterdir())  # the other run kept aside


def test_a_change_of_what_is_cached_keeps_the_trained_brains(tmp_path, monkeypatch):
    """The brains + cache stage reruns when only the cache's inputs changed, but a finished brain of
    the same brain inputs is resumed (kept, its cache filled), not moved aside and retrained."""
    from textdreamer.config import load_config

    jobs: list[dict] = []
    monkeypatch.setattr(pipeline, "run_jobs", lambda j, log_dir, width: jobs.append(j))
    cfg = load_config("tiny", pipeline=True)
    dirs = {"state": tmp_path / "brains" / "state"}
    draws = {"seed": 0, "iterations": 4, "batch_size": 4, "train_max_episodes": 0}
    inputs = {"brain": {"lr": 0.001}, "cache": {"hops": 1, "draws": draws}, "after": []}

    def stage(**changed):
        pipeline.brains_and_caches(
            {**inputs, **changed}, tmp_path, "SYN", tmp_path / "lm", tmp_path / "f.h5", cfg, dirs, tmp_path
        )
        (dirs["state"] / "state.json").parent.mkdir(parents=True, exist_ok=True)
        (dirs["state"] / "state.json").write_text("{}")  # the brain finished
        (train, train_kw), (fill, fill_kw) = jobs[-1]["brain_state"]
        assert fill is pipeline.fill_cache and fill_kw["draws"] == {**inputs, **changed}["cache"]["draws"]
        return train_kw["resume"]

    assert stage() is False
    assert stage(cache={"hops": 2, "draws": {**draws, "iterations": 8}}) is True
    assert not list(dirs["state"].parent.glob("state.old-*"))
    assert stage(brain={"lr": 0.002}) is False  # other brain inputs: a fresh brain, the old one kept aside
    assert len(list(dirs["state"].parent.glob("state.old-*"))) == 1


# ---- stages keyed by their data: the files each stage reads ---------------------------------------------


def edit(path, text: str | None = None) -> None:
    """Change a file's content (``text``, else one byte more), keeping its size's digest honest."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text if text is not None else (path.read_text() if path.is_file() else "") + " ")


@pytest.mark.parametrize(
    "file, rerun_from",
    [
        (f"world/{CAPTIONS}/s1.json.gz", "featurize"),  # the features are made of the captions
        ("world/connectivity/s1_connectivity.json", "featurize"),
        ("world/connectivity/scans.txt", "featurize"),
        ("world/annotations/SYN_val_seen.json", "featurize"),  # its instructions are encoded ahead there
        ("world/rooms.json", "labels"),  # a new file the labels read (the oracle teacher's rooms)
        ("world/features/captions.hdf5", LM),  # featurize's output, read first by the baseline beside the LM
        ("world/labels/state_train.jsonl", LM),  # the LM's corpus holds the train labels
        ("world/labels/imagination_val_seen.jsonl", "brains + cache"),  # a brain's validation labels only
    ],
)
def test_a_changed_file_reruns_the_first_stage_that_reads_it_and_the_later_ones(tmp_path, ran, file, rerun_from):
    out = tmp_path / "run"
    run(out, ran)
    edit(out / file)
    done, status = run(out, ran)
    assert done == list(STAGES[STAGES.index(rerun_from) :]), status
    assert run(out, ran)[0] == []  # the markers hold the file's new digest


def test_a_file_rewritten_with_the_same_bytes_reruns_nothing(tmp_path, ran):
    """The digests are of the content: a rewrite (a new mtime) of the same bytes is no change."""
    out = tmp_path / "run"
    run(out, ran)
    for rel in WORLD_FILES:
        path = out / "world" / rel
        path.write_bytes(path.read_bytes())
    assert run(out, ran)[0] == []


def test_a_moved_run_folder_stays_up_to_date(tmp_path, ran):
    """No stage input holds the run folder's absolute path (the generated world, the compared rows'
    directories, the files are named relative to it): the moved run reruns nothing."""
    out = tmp_path / "run"
    run(out, ran)
    for marker in (out / ".stages").glob("*.json"):
        assert str(tmp_path) not in json.dumps(json.loads(marker.read_text())["inputs"]), marker.name
    moved = tmp_path / "elsewhere" / "moved"
    moved.parent.mkdir()
    shutil.move(out, moved)
    assert run(moved, ran)[0] == []
    edit(moved / "world" / CAPTIONS / "s1.json.gz")  # and its files are still watched where they now are
    assert run(moved, ran)[0] == list(STAGES[1:])


@pytest.mark.parametrize(
    "file, rerun_from",
    [
        ("annotations/REVERIE_val_unseen.json", "zero-shot"),  # read by the zero-shot rows alone
        ("annotations/R2R_val_unseen.json", "featurize"),  # R2R's: the policies' (R4R joins its paths too)
        ("objects/REVERIE_BBoxes.json", "labels"),  # the views' objects: the labels' texts
    ],
)
def test_on_a_dataset_root_only_the_stages_that_read_a_changed_file_rerun(tmp_path, ran, tiny_root, file, rerun_from):
    out = tmp_path / "run"
    assert run(out, ran, root=tiny_root)[0] == list(ROOT_STAGES)
    assert run(out, ran, root=tiny_root)[0] == []
    edit(tiny_root / file, (tiny_root / file).read_text() + "\n")
    assert run(out, ran, root=tiny_root)[0] == list(ROOT_STAGES[ROOT_STAGES.index(rerun_from) :])
    moved = tmp_path / "moved"  # the run folder moves; the root (outside it) stays where it is
    shutil.move(out, moved)
    assert run(moved, ran, root=tiny_root)[0] == []


def legacy_markers(out) -> None:
    """Rewrite a run's markers as the code before the data digests wrote them: no "data", the world's
    and the rows' absolute paths, each digest over those inputs (and the later stages' "after" lists
    holding them)."""
    old_of: dict[str, str] = {}
    for name in STAGES:
        marker = out / ".stages" / f"{name}.json"
        done = json.loads(marker.read_text())
        inputs = {k: v for k, v in done["inputs"].items() if k != "data"}
        if name == "featurize":
            inputs["root"] = str(out / "world")
        if "agents" in inputs:
            inputs["agents"] = {k: str(out / v[4:]) if v.startswith("out:") else v for k, v in inputs["agents"].items()}
        if "after" in inputs:
            inputs["after"] = [old_of[d] for d in inputs["after"]]
        old_of[done["digest"]] = pipeline._digest(inputs)
        marker.write_text(json.dumps({**done, "digest": old_of[done["digest"]], "inputs": inputs}))


def test_markers_written_before_the_data_digests_are_kept_and_then_watch_the_files(tmp_path, ran):
    """A run made before the stages read their files' digests reruns nothing (nothing retrains): its
    markers are taken as made from today's files and given their digests, so a later change is seen."""
    out = tmp_path / "run"
    run(out, ran)
    legacy_markers(out)
    assert run(out, ran)[0] == []
    upgraded = {m.stem for m in (out / ".stages").glob("*.json") if "data" in json.loads(m.read_text())["inputs"]}
    assert upgraded == set(STAGES) - {"world", "figures"}  # (these two read no file of the root)
    assert run(out, ran)[0] == []
    edit(out / "world" / "labels" / "state_train.jsonl")
    assert run(out, ran)[0] == list(STAGES[STAGES.index(LM) :])
    legacy_markers(out)  # an old marker that differs otherwise still reruns
    assert run(out, ran, "brain.lr=0.002")[0] == list(STAGES[STAGES.index("brains + cache") :])


def test_a_training_tag_written_before_the_data_digests_resumes_and_is_rewritten(tmp_path):
    run_dir = tmp_path / "brain"
    run_dir.mkdir()
    (run_dir / "state.json").write_text("{}")
    tag = tmp_path / "brain.inputs"
    tag.write_text("old")
    assert pipeline._fresh_or_resume(run_dir, "new", legacy="old") is True and tag.read_text() == "new"
    assert pipeline._fresh_or_resume(run_dir, "new", legacy="old") is True  # the new tag matches itself
    assert pipeline._fresh_or_resume(run_dir, "other", legacy="old") is False  # other files: a fresh run
    assert [p.name.startswith("brain.old-") for p in tmp_path.iterdir() if p.is_dir()].count(True) == 1


def test_the_lm_and_the_baseline_retrain_when_the_files_they_read_change(tmp_path, monkeypatch):
    """lm_and_baseline's two tags hold the digests of their own side's files: a changed labels file
    retrains the LM (not the baseline), a changed feature file the baseline (not the LM)."""
    from textdreamer.config import load_config

    calls = _fake_lm_and_policy(monkeypatch)
    cfg = load_config("tiny", ["run.jobs=1"], pipeline=True)

    def stage(lm_data, base_data):
        inputs = {"lm": {"steps": 1}, "policy": {}, "train": {}, "data": {"lm": lm_data, "baseline": base_data}}
        args = (tmp_path, "SYN", cfg.lm, tmp_path / "lm", tmp_path / "f.h5", cfg, tmp_path / "pre", tmp_path / "logs")
        pipeline.lm_and_baseline(inputs, *args)

    stage({"labels": "a"}, {"features": "x"})
    stage({"labels": "a"}, {"features": "x"})  # the same files: the finished LM is kept, the baseline resumes
    stage({"labels": "b"}, {"features": "x"})
    stage({"labels": "b"}, {"features": "y"})
    assert calls == ["lm", "policy resume=False", "policy resume=True", "lm", "policy resume=True"] + [
        "policy resume=False"
    ]


def test_featurize_rebuilds_a_feature_file_of_other_captions(tmp_path, monkeypatch, capsys):
    """The features (shared by the runs on a root) are rebuilt when the captions or connectivity they
    were made of changed (their tag); a file without a tag (older code's) is kept and tagged."""
    import textdreamer.data.featurize as featurize_mod

    built: list[int] = []

    class Stats:
        def to_dict(self):
            return {}

    def fake_featurize(root, source):
        built.append(1)
        (tmp_path / "features.hdf5").write_text(f"built {len(built)}")
        return Stats()

    monkeypatch.setattr(featurize_mod, "featurize", fake_featurize)
    monkeypatch.setattr(pipeline, "DatasetRoot", lambda root: root)
    features = tmp_path / "features.hdf5"

    def stage(captions):
        pipeline.featurize_captions(tmp_path, features, inputs={"data": {"features": {"captions": captions}}})

    features.write_text("older code's")
    stage("a")
    assert built == [] and features.read_text() == "older code's"  # kept and tagged
    stage("a")
    assert built == []
    stage("b")
    assert built == [1] and features.read_text() == "built 1"
    assert "built from other captions or connectivity files; featurizing again" in capsys.readouterr().out
    stage("b")
    assert built == [1]


def test_labels_of_a_split_whose_files_changed_are_collected_again(tmp_path, monkeypatch):
    """The labels stage drops the dataset's records of a split whose annotation (or the shared files)
    changed since they were written, keeps the other splits' and other datasets' records, then collects."""
    import textdreamer.brains.labels as labels_mod

    seen: list[dict] = []
    root = type("Root", (), {"labels_dir": lambda self: tmp_path / "labels"})()
    monkeypatch.setattr(pipeline, "DatasetRoot", lambda path: root)
    monkeypatch.setattr(labels_mod, "default_splits", lambda r, ds: ["train", "val_seen"])
    monkeypatch.setattr(labels_mod, "labels_path", lambda r, kind, s: tmp_path / "labels" / f"{kind}_{s}.jsonl")

    def fake_collect(r, dataset, kind, splits):
        seen.append({s: (tmp_path / "labels" / f"{kind}_{s}.jsonl").read_text().count("\n") for s in splits})
        return {}

    monkeypatch.setattr(labels_mod, "collect_labels", fake_collect)
    (tmp_path / "labels").mkdir()
    for kind in pipeline.BRAIN_KINDS:
        for s in ("train", "val_seen"):
            lines = [{"dataset": "SYN", "key": "x"}, {"dataset": "R2R", "key": "y"}]
            (tmp_path / "labels" / f"{kind}_{s}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))

    def stage(train, val_seen, shared="s"):
        seen.clear()
        pipeline.collect(
            tmp_path, "SYN", {"data": {"shared": shared, "splits": {"train": train, "val_seen": val_seen}}}
        )
        return seen[0]

    assert stage("t", "v") == {"train": 2, "val_seen": 2}  # no tag (older code's labels): kept
    assert stage("t", "v") == {"train": 2, "val_seen": 2}
    assert stage("t", "v2") == {"train": 2, "val_seen": 1}  # SYN's val_seen records dropped, R2R's kept
    assert json.loads((tmp_path / "labels" / "imagination_val_seen.jsonl").read_text())["dataset"] == "R2R"
    assert stage("t", "v2", shared="s2") == {"train": 1, "val_seen": 1}  # the shared files: every split's


def _fake_lm_and_policy(monkeypatch) -> list[str]:
    """The pipeline's LM pretraining and policy training replaced by stubs that leave their outputs; the
    returned list records their calls ("lm", "policy resume=...")."""
    calls: list[str] = []

    def fake_pretrain(root, dataset, lm, out, resume=False):
        calls.append("lm")
        out.mkdir(parents=True, exist_ok=True)
        (out / "pretrain_metrics.json").write_text("{}")

    def fake_policy(cfg, root, dataset, features, out, resume):
        calls.append(f"policy resume={resume}")
        out.mkdir(parents=True, exist_ok=True)
        (out / "checkpoints.json").write_text("{}")

    monkeypatch.setattr(pipeline, "pretrain", fake_pretrain)
    monkeypatch.setattr(pipeline, "train_policy", fake_policy)
    return calls
