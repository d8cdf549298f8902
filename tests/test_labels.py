"""Brain labels: record layout, state/imagination targets, resumability, splitter and aligner on SYN."""

from __future__ import annotations

import json
import math

import pytest

from textdreamer.brains import labels as L
from textdreamer.brains.aligner import Aligner, evaluate, split_instruction
from textdreamer.brains.directions import candidates, direction_word, move_heading
from textdreamer.brains.labels import ResumableJSONL, collect_labels, labels_path, read_labels, state_target
from textdreamer.brains.text import Condenser, LandmarkFinder, clean_phrase, object_phrase
from textdreamer.cli import main
from textdreamer.data.root import DatasetRoot
from textdreamer.data.views import ViewText
from textdreamer.errors import ConfigError, DataError


@pytest.fixture(scope="module")
def syn_root(tmp_path_factory):
    """A tiny SYN world from the generator."""
    out = tmp_path_factory.mktemp("syn") / "root"
    assert main(["world", "generate", "--out", str(out), "--config", "tiny"]) == 0
    return DatasetRoot(out)


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_directions_on_tiny_graph(tiny_root):
    g = DatasetRoot(tiny_root).graph("scanA")
    # a0 -> a1 is +x (heading 90 deg); a0 -> a3 is +y (heading 0).
    assert direction_word(g, "a0", "a1", math.pi / 2) == "ahead"
    assert direction_word(g, "a0", "a3", math.pi / 2) == "left"
    assert direction_word(g, "a1", "a0", math.pi / 2) == "behind"
    assert direction_word(g, "a1", "a4", math.pi) == "behind" and direction_word(g, "a1", "a4", math.pi / 2) == "left"
    assert [w for _, w in candidates(g, "a1", math.pi / 2)] == ["ahead", "left", "behind"]
    gb = DatasetRoot(tiny_root).graph("scanB")
    assert direction_word(gb, "b1", "b2", 0.0) == "up" and direction_word(gb, "b2", "b1", 0.0) == "down"
    # The heading at a step is the direction of the last move; step 0 keeps the episode heading.
    path = ["a0", "a1", "a1", "a4"]
    assert move_heading(g, path, 0, 1.0) == 1.0
    assert move_heading(g, path, 2, 1.0) == pytest.approx(math.pi / 2)
    assert move_heading(g, path, 3, 1.0) == pytest.approx(0.0)


def test_records_along_paths(tiny_root):
    root = DatasetRoot(tiny_root)
    s = collect_labels(root, "R2R", "imagination", ["train", "test"])
    recs = _lines(labels_path(root, "imagination", "train"))
    eps = root.episodes("R2R", "train")
    assert len(recs) == sum(len(e.path) for e in eps) == s["train"]["written"]
    assert s["test"]["written"] == 0  # test has no paths
    first = next(r for r in recs if r["instr_id"] == "1_0" and r["step"] == 1)
    assert first["viewpoint"] == "a1" and first["heading"] == pytest.approx(math.pi / 2, abs=1e-5)
    assert first["target"] == (
        "ahead: a hallway with a red rug; left: a bedroom with a blue bed and a lamp; "
        "behind: a kitchen with a white fridge and a wooden table"
    )
    assert first["candidates"] == [["a2", "ahead"], ["a4", "left"], ["a0", "behind"]]
    assert all(len(r["target"].split()) <= L.MAX_TARGET_WORDS for r in recs)
    stair = next(r for r in recs if r["instr_id"] == "2_0" and r["step"] == 2)
    assert stair["target"] == "up: an office with a black desk; down: a living room with a red sofa"


def test_state_target_format():
    lf = LandmarkFinder({"sofa", "kitchen", "stairs", "table"})
    segs = ["Walk past the red sofa,", "turn left into the kitchen.", "Go up the stairs", "and stop."]
    assert state_target(segs, 0, lf) == "done: nothing yet; now: Walk past the red sofa; next landmark: red sofa"
    assert state_target(segs, 3, lf) == (
        "done: ... turn left into the kitchen, Go up the stairs; now: stop; next landmark: none"
    )
    assert state_target(segs, 1, lf).endswith("now: turn left into the kitchen; next landmark: kitchen")


def test_oracle_state_labels_follow_sub_instructions(syn_root):
    collect_labels(syn_root, "SYN", "state", ["val_unseen"])
    recs = read_labels(labels_path(syn_root, "state", "val_unseen"), "SYN")
    eps = {e.instr_id: e for e in syn_root.episodes("SYN", "val_unseen")}
    assert len(recs) == sum(len(e.path) for e in eps.values())
    for r in recs:
        subs = eps[r["instr_id"]].sub_instructions
        cur = L.oracle_current(subs, r["step"])
        now = L._clause(subs[cur]["text"])
        assert r["target"].startswith("done: ") and f"; now: {now}; next landmark: " in r["target"]
        assert r["teacher"] == "oracle"
        assert (r["step"] == 0) <= r["target"].startswith("done: nothing yet")


def test_oracle_needs_sub_instructions(tiny_root):
    with pytest.raises(DataError, match="sub_instructions"):
        collect_labels(DatasetRoot(tiny_root), "R2R", "state", ["train"], teacher="oracle")
    with pytest.raises(ConfigError, match="teacher"):
        collect_labels(DatasetRoot(tiny_root), "R2R", "imagination", ["train"], teacher="oracle")


def test_resume_after_interruption(syn_root, monkeypatch):
    path = labels_path(syn_root, "imagination", "train")
    if path.exists():
        path.unlink()
    full = sum(len(e.path) for e in syn_root.episodes("SYN", "train"))
    count = {"n": 0}

    def boom(rec):
        count["n"] += 1
        if count["n"] == 7:
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError, match="killed"):
        collect_labels(syn_root, "SYN", "imagination", ["train"], on_record=boom)
    assert len(_lines(path)) == 7
    # A crash in the middle of a write leaves a truncated line: it is dropped and redone.
    with open(path, "a") as f:
        f.write('{"key": "SYN:half')
    s = collect_labels(syn_root, "SYN", "imagination", ["train"])
    assert s["train"]["dropped_partial"] == 1 and s["train"]["written"] == full - 7
    recs = _lines(path)
    keys = [r["key"] for r in recs]
    assert len(keys) == len(set(keys)) == full
    again = collect_labels(syn_root, "SYN", "imagination", ["train"])
    assert again["train"]["written"] == 0 and len(_lines(path)) == full


def test_off_path_state_labels_are_the_nearest_steps(tmp_path):
    """``off_path=1``: every viewpoint 1 hop off a path gets its oracle_step's label at the heading of its
    arrival from that step; the path's own records and ``episode_labels`` stay as they were."""
    assert main(["world", "generate", "--out", str(tmp_path / "w"), "--config", "tiny"]) == 0
    root = DatasetRoot(tmp_path / "w")
    s = collect_labels(root, "SYN", "state", ["val_seen"], off_path=1)
    recs = read_labels(labels_path(root, "state", "val_seen"), "SYN")
    on = {r["key"]: r for r in recs if "@" not in r["key"]}
    off = [r for r in recs if "@" in r["key"]]
    eps = {e.instr_id: e for e in root.episodes("SYN", "val_seen")}
    assert len(on) == sum(len(e.path) for e in eps.values()) and off
    expected = 0
    for ep in eps.values():
        g = root.graph(ep.scan)
        hops = g.hops[[g.idx(v) for v in ep.path]].min(0)
        expected += int((hops == 1).sum())
    assert s["val_seen"]["written"] == len(recs) == len(on) + expected
    for r in off:
        ep = eps[r["instr_id"]]
        g = root.graph(ep.scan)
        assert r["viewpoint"] not in ep.path and r["key"] == f"SYN:{ep.instr_id}:{r['step']}@{r['viewpoint']}"
        assert r["step"] == L.oracle_step(g.hops, [g.idx(v) for v in ep.path], g.idx(r["viewpoint"]))
        assert r["target"] == on[f"SYN:{ep.instr_id}:{r['step']}"]["target"]  # the nearest step's label
        walk = g.shortest_path(ep.path[r["step"]], r["viewpoint"])
        assert r["heading"] == pytest.approx(g.heading_elevation(walk[-2], walk[-1])[0], abs=1e-5)
    ep = next(iter(eps.values()))
    assert sorted(L.episode_labels(root, "SYN", "state", ep.instr_id)) == list(range(len(ep.path)))
    again = collect_labels(root, "SYN", "state", ["val_seen"], off_path=1)
    assert again["val_seen"]["written"] == 0 and again["val_seen"]["skipped"] == len(recs)
    with pytest.raises(ConfigError, match=r"off_path \(labels collect --off-path\) must be >= 0"):
        collect_labels(root, "SYN", "state", ["val_seen"], off_path=-1)
    with pytest.raises(ConfigError, match="--teacher oracle or aligner"):  # before any API client exists
        collect_labels(root, "SYN", "state", ["val_seen"], teacher="api", off_path=1)


def test_resumable_jsonl_keeps_complete_lines(tmp_path):
    p = tmp_path / "x.jsonl"
    p.write_text('{"key": "a"}\n{"key": "b"}\n{"key": "c"')
    w = ResumableJSONL(p)
    assert w.done == {"a", "b"} and w.dropped == 1
    w.append({"key": "c"})
    w.close()
    assert [r["key"] for r in _lines(p)] == ["a", "b", "c"]


def test_split_instruction_rules():
    s = "Walk out of the bedroom and turn left, then go past the table and chairs. Stop at the red sofa, wait there."
    assert [s[a:b] for a, b in split_instruction(s)] == [
        "Walk out of the bedroom",
        "and turn left",
        "then go past the table and chairs.",
        "Stop at the red sofa",
        "wait there.",
    ]
    t = "Go to the sofa and the table"
    assert [t[a:b] for a, b in split_instruction(t)] == [t]


def test_aligner_beats_length_prior_on_syn(syn_root):
    m = evaluate(syn_root, "SYN", "val_unseen")
    assert m["steps"] > 50
    assert m["step_acc_oracle_clauses"] > m["step_acc_prior_only"]
    assert m["step_acc_oracle_clauses"] >= 0.85 and m["step_acc_end_to_end"] >= 0.75


def test_aligner_labels_monotone(syn_root):
    al = Aligner(syn_root, ViewText(syn_root))
    for ep in syn_root.episodes("SYN", "train")[:20]:
        clauses, ks = al.align(ep)
        assert len(ks) == len(ep.path) and ks[0] == 0 and ks[-1] == len(clauses) - 1
        assert all(a <= b for a, b in zip(ks[:-1], ks[1:]))


def test_condenser_rules(syn_root):
    assert clean_phrase("A blurry photo of a white fridge.") == "white fridge"
    assert object_phrase("a blue bed next to a striped armchair") == "blue bed"
    c = Condenser(ViewText(syn_root))
    scan = syn_root.scans[0]
    vp = syn_root.graph(scan).viewpoints[0]
    text = c.describe(scan, vp)
    assert text and len(text.split()) <= 12 and text.count(" and ") <= 1


def test_labels_cli(syn_root, capsys):
    rc = main(
        [
            "labels",
            "collect",
            "--root",
            str(syn_root.path),
            "--dataset",
            "SYN",
            "--brain",
            "state",
            "--teacher",
            "aligner",
            "--split",
            "val_seen",
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["val_seen"]["written"] > 0
    recs = read_labels(labels_path(syn_root, "state", "val_seen"))
    assert all(r["teacher"] == "aligner" and "; now: " in r["target"] for r in recs)


def test_real_r2r_labels_both_brains(real_root, tmp_path):
    root = DatasetRoot(real_root, work=tmp_path)
    for brain in ("state", "imagination"):
        s = collect_labels(root, "R2R", brain, ["val_seen"], limit=12)
        assert s["val_seen"]["written"] == 12
        recs = read_labels(labels_path(root, brain, "val_seen"), "R2R")
        assert len(recs) == 12 and all(r["target"] for r in recs)
        if brain == "state":
            assert all(r["teacher"] == "aligner" and "; now: " in r["target"] for r in recs)
        else:
            assert all(len(r["target"].split()) <= L.MAX_TARGET_WORDS and r["candidates"] for r in recs)
