"""SYN world: determinism, real formats through the loaders, visibility limits, alignment, splits, CLI errors, plot."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from textdreamer.cli import main
from textdreamer.commands.world import world_config
from textdreamer.config import PRESET_DIR
from textdreamer.data.root import DatasetRoot
from textdreamer.data.views import ViewText
from textdreamer.world import generate as gen
from textdreamer.world.speaker import TURN_WORDS, side_of, turn_class

SPLITS = ("train", "val_seen", "val_unseen", "test")


def _generate(out: Path, *extra: str) -> Path:
    assert main(["world", "generate", "--out", str(out), "--config", "tiny", "--no-progress", *extra]) == 0
    return out


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return _generate(tmp_path_factory.mktemp("syn") / "root")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_other_world(world, tmp_path):
    again = _generate(tmp_path / "again")
    assert _files(world) == _files(again)
    other = _generate(tmp_path / "other", "--seed", "1")
    assert (other / "connectivity" / "scans.txt").read_text() != (world / "connectivity" / "scans.txt").read_text()


def test_layout_of_the_root(world):
    for rel in (
        "connectivity/scans.txt",
        "objects/REVERIE_BBoxes.json",
        "rooms.json",
        "landmarks.json",
        *(f"annotations/SYN_{s}.json" for s in SPLITS),
    ):
        assert (world / rel).is_file(), rel
    scans = (world / "connectivity" / "scans.txt").read_text().split()
    assert len(scans) == 5 and all(len(s) == 11 for s in scans)
    for s in scans:
        assert (world / "connectivity" / f"{s}_connectivity.json").is_file()
        assert (world / gen.CAPTION_DIR / f"{s}.json.gz").is_file()
    with open(world / gen.CAPTION_DIR / f"{scans[0]}.json.gz", "rb") as f:
        head = f.read(10)
    assert head[:2] == b"\x1f\x8b" and head[4:8] == b"\0\0\0\0"  # gzip, mtime 0


def test_connectivity_format(world):
    root = DatasetRoot(world)
    n_excluded = 0
    for scan in root.scans:
        entries = json.loads((world / "connectivity" / f"{scan}_connectivity.json").read_text())
        n = len(entries)
        unob = np.array([e["unobstructed"] for e in entries])
        vis = np.array([e["visible"] for e in entries])
        assert unob.shape == vis.shape == (n, n) and (unob == unob.T).all() and not unob.diagonal().any()
        assert (vis | ~unob).all()  # unobstructed implies visible
        for e in entries:
            assert set(e) == {"image_id", "pose", "included", "visible", "unobstructed", "height"}
            assert len(e["image_id"]) == 32 and len(e["pose"]) == 16 and e["pose"][12:] == [0, 0, 0, 1]
            assert 1.3 < e["height"] < 1.7
        n_excluded += sum(not e["included"] for e in entries)
        g = root.graph(scan)
        assert 8 <= g.num_nodes <= 60
        zs = np.array([e["pose"][11] for e in entries if e["included"]])
        assert np.allclose(np.sort(g.positions[:, 2]), np.sort(zs))
        assert np.isfinite(g.dist).all()  # every house is connected
        lengths = [np.linalg.norm(g.positions[i] - g.positions[j]) for i, ns in enumerate(g.neighbors) for j in ns]
        assert 1.0 < min(lengths) and max(lengths) < 5.0
    assert n_excluded > 0  # a few non-included viewpoints, as real scans


def test_episodes_load_validate_and_are_shortest_paths(world):
    root = DatasetRoot(world)
    assert set(root.datasets()["SYN"]) == set(SPLITS)
    for split in SPLITS:
        eps = root.episodes("SYN", split)
        assert eps, split
        raw = json.loads((world / "annotations" / f"SYN_{split}.json").read_text())
        for rec in raw:
            assert set(rec) == {"distance", "scan", "path_id", "path", "heading", "instructions", "sub_instructions"}
            assert isinstance(rec["path_id"], int) and len(rec["instructions"]) == 3
            g = root.graph(rec["scan"])
            assert 4 <= len(rec["path"]) - 1 <= 6
            assert g.shortest_path(rec["path"][0], rec["path"][-1]) == rec["path"]
            assert rec["distance"] == round(g.path_length(rec["path"]), 2)
            assert 0 <= rec["heading"] < 2 * math.pi
        for ep in eps:
            assert ep.has_goal and ep.instr_id == f"{ep.path_id}_{ep.instr_id.rsplit('_', 1)[1]}"
            assert 12 <= len(ep.instruction.split()) <= 70


def test_sub_instruction_spans_cover_the_path(world):
    root = DatasetRoot(world)
    for split in SPLITS:
        for ep in root.episodes("SYN", split):
            subs = ep.sub_instructions
            assert 2 <= len(subs) <= 6
            assert subs[0]["span"][0] == 0 and subs[-1]["span"][1] == len(ep.path) - 1
            for a, b in zip(subs[:-1], subs[1:]):
                assert b["span"][0] == a["span"][1] + 1  # contiguous, monotone
            assert all(s["span"][0] <= s["span"][1] for s in subs)
            assert " ".join(s["text"] for s in subs) == ep.instruction


def test_first_turn_word_matches_geometry(world):
    root = DatasetRoot(world)
    checked = 0
    phrase_class = {p: c for c, ps in TURN_WORDS.items() for p in ps}
    for ep in root.episodes("SYN", "train"):
        first = ep.sub_instructions[0]["text"].lower()
        said = [c for p, c in phrase_class.items() if first.startswith(p)]
        if not said:
            continue
        h, _ = root.graph(ep.scan).heading_elevation(ep.path[0], ep.path[1])
        rel = (h - ep.heading + math.pi) % (2 * math.pi) - math.pi
        assert said[0] == turn_class(rel), (ep.instr_id, first, math.degrees(rel))
        checked += 1
    assert checked > 10


def test_turn_and_side_words():
    assert turn_class(math.radians(90)) == "right" and turn_class(math.radians(-90)) == "left"
    assert turn_class(math.radians(175)) == "around" and turn_class(math.radians(10)) is None
    assert turn_class(math.radians(40)) == "slight right"
    # walking north (+y), a point to the east (+x) is on the right
    assert side_of(0.0, np.zeros(3), np.array([2.0, 0.5, 0])) == "right"
    assert side_of(0.0, np.zeros(3), np.array([-2.0, 0.5, 0])) == "left"
    assert side_of(0.0, np.zeros(3), np.array([0.0, 3.0, 0])) is None


def test_splits_like_r2r(world):
    root = DatasetRoot(world)
    scans = {s: {e.scan for e in root.episodes("SYN", s)} for s in SPLITS}
    assert scans["val_seen"] <= scans["train"]
    assert not scans["train"] & scans["val_unseen"] and not scans["train"] & scans["test"]
    assert not scans["val_unseen"] & scans["test"]
    pairs = lambda s: {(e.start, e.goal) for e in root.episodes("SYN", s)}  # noqa: E731
    assert not pairs("train") & pairs("val_seen")
    ids = [e.path_id for s in SPLITS for e in root.episodes("SYN", s) if e.instr_id.endswith("_0")]
    assert len(ids) == len(set(ids))


def test_bboxes_and_rooms(world):
    root = DatasetRoot(world)
    rooms = json.loads((world / "rooms.json").read_text())
    assert set(rooms) == set(root.scans)
    names = set()
    for scan in root.scans:
        g = root.graph(scan)
        for vp in g.viewpoints:
            entry = root.bboxes[f"{scan}_{vp}"]
            for obj in entry.values():
                names.add(obj["name"])
                assert " " not in obj["name"]
                assert obj["visible_pos"] == sorted(set(obj["visible_pos"]))
                assert len(obj["visible_pos"]) == len(obj["bbox2d"]) >= 1
                for ix, (x, y, w, h) in zip(obj["visible_pos"], obj["bbox2d"]):
                    assert 0 <= ix < 36 and 0 <= x and 0 <= y and w > 0 and h > 0 and x + w <= 640 and y + h <= 480
        for _rid, r in rooms[scan]["rooms"].items():
            for o in r["objects"].values():
                assert o["label"].endswith(o["category"]) and o["name"] == o["category"].replace(" ", "#")
    assert any("#" in n for n in names)
    assert len(root.bboxes) == sum(root.graph(s).num_nodes for s in root.scans)  # included viewpoints only


def test_visibility_stops_at_the_next_room(world):
    root = DatasetRoot(world)
    rooms = json.loads((world / "rooms.json").read_text())
    through, own, adjacent_total = 0, 0, 0
    for scan in root.scans:
        info = rooms[scan]
        room_of_obj = {oid: rid for rid, r in info["rooms"].items() for oid in r["objects"]}
        for vp in root.graph(scan).viewpoints:
            mine = info["viewpoints"][vp]["room"]
            nxt = set(info["rooms"][mine]["doors"])
            seen = set(root.bboxes[f"{scan}_{vp}"])
            for oid in seen:
                assert room_of_obj[oid] == mine or room_of_obj[oid] in nxt, (scan, vp, oid)
                through += room_of_obj[oid] != mine
                own += room_of_obj[oid] == mine
            adjacent_total += sum(len(info["rooms"][r]["objects"]) for r in nxt)
    assert through > 0 and own > through
    assert through < 0.5 * adjacent_total  # only part of the next room is seen


def test_captions_format_and_view_text(world):
    root = DatasetRoot(world)
    vt = ViewText(root)
    scan = root.scans[0]
    caps = json.load(gzip.open(root.captions_file(scan)))
    assert set(caps) == set(root.graph(scan).viewpoints)
    n_dense, door_views = 0, 0
    for vp, views in caps.items():
        assert set(views) == {str(i) for i in range(36)}
        for _ix, v in views.items():
            assert set(v) == {"global_cap", "dense_cap"} and v["global_cap"]
            door_views += "doorway" in v["global_cap"] or "door to" in v["global_cap"]
            for d in v["dense_cap"]:
                assert set(d) == {"obj_class", "coordinates", "confidence", "caption"}
                x1, y1, x2, y2 = map(int, d["coordinates"].split())
                assert 0 <= x1 <= x2 < 640 and 0 <= y1 <= y2 < 480
                assert isinstance(d["confidence"], str) and 0.3 <= float(d["confidence"]) <= 0.95
                n_dense += 1
        assert vt.global_caption(scan, vp, 12) == views["12"]["global_cap"]
    assert n_dense > 0 and door_views > 0


def test_captioner_room_error_rate(tmp_path):
    def room_words_wrong(root_dir: Path) -> float:
        root = DatasetRoot(root_dir)
        rooms = json.loads((root_dir / "rooms.json").read_text())
        wrong = total = 0
        for scan in root.scans[:2]:
            for vp, views in json.load(gzip.open(root.captions_file(scan))).items():
                rtype = rooms[scan]["viewpoints"][vp]["type"]
                word = {"stairs": "staircase"}.get(rtype, rtype)
                for v in views.values():
                    cap = v["global_cap"]
                    if "door" in cap or "stair" in cap or "ceiling with" in cap or "close up" in cap:
                        continue
                    total += 1
                    wrong += word not in cap
        return wrong / total

    clean = room_words_wrong(
        _generate(
            tmp_path / "clean", "caption_room_error_rate=0", "test_houses=0", "val_unseen_houses=1", "train_houses=1"
        )
    )
    noisy = room_words_wrong(
        _generate(
            tmp_path / "noisy", "caption_room_error_rate=0.5", "test_houses=0", "val_unseen_houses=1", "train_houses=1"
        )
    )
    assert clean < 0.25 < noisy  # clean: only captions of views without a room word


def test_stats_command(world, capsys):
    assert main(["world", "stats", "--root", str(world)]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["all"]["houses"] == 5
    for split in SPLITS:
        s = stats[split]
        assert s["instructions"] == 3 * s["paths"] > 0
        assert 4 <= s["hops_mean"] <= 6 and 0 <= s["goal_landmark_visible_from_start"] <= 1
        assert 15 <= s["words_mean"] <= 45


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--config", "huge"], "invalid choice"),
        (["--preset", "huge"], "invalid choice"),  # the deprecated spelling of --config
        (["train_houses=-2"], "train_houses"),
        (["world.rooms_per_floor_min=9", "world.rooms_per_floor_max=5"], "rooms_per_floor_min"),
        (["policy.lr=1"], "world"),
        (["caption_room_error_rate=1.5"], "caption_room_error_rate"),
    ],
)
def test_bad_arguments_exit_2_one_line_nothing_written(tmp_path, capsys, argv, needle):
    out = tmp_path / "root"
    assert _run(["world", "generate", "--out", str(out), "--no-progress", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err
    assert list(tmp_path.iterdir()) == []


def _run(argv) -> int:
    """Exit code of the CLI, argparse's own errors (SystemExit) included."""
    try:
        return main(argv)
    except SystemExit as e:
        return int(e.code)


def test_existing_output_needs_overwrite(world, tmp_path, capsys):
    out = tmp_path / "root"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(["world", "generate", "--out", str(out), "--preset", "tiny", "--no-progress"]) == 2  # (--config)
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--overwrite" in err and (out / "keep.txt").is_file()
    _generate(out, "--overwrite")
    assert not (out / "keep.txt").exists() and _files(out) == _files(world)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["root"]  # no temporary folders left


def test_failure_leaves_nothing_behind(tmp_path, monkeypatch):
    def boom(root, cfg, progress):
        (root / "connectivity").mkdir(parents=True)
        (root / "connectivity" / "scans.txt").write_text("half\n")
        raise RuntimeError("disk full")

    monkeypatch.setattr(gen, "_write_root", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        gen.generate_world(tmp_path / "root", world_config("tiny", []), progress=False)
    assert list(tmp_path.iterdir()) == []


def test_presets():
    tiny, cpu, large = (world_config(p, []) for p in ("tiny", "cpu", "large"))
    assert world_config("paper", []) == large
    assert yaml.safe_load((PRESET_DIR / "world" / "large.yaml").read_text()) == yaml.safe_load(
        (PRESET_DIR / "world" / "paper.yaml").read_text()
    )
    assert (large.train_houses, large.val_unseen_houses, large.test_houses) == (61, 11, 18)
    assert tiny.train_houses + tiny.val_unseen_houses + tiny.test_houses <= 6 < cpu.train_houses
    assert world_config("tiny", ["seed=7"]).seed == 7 and world_config("tiny", [], seed=3).seed == 3


def test_plot_house_writes_png(world, tmp_path, capsys):
    root = DatasetRoot(world)
    ep = root.episodes("SYN", "val_unseen")[0]
    out = tmp_path / "house.png"
    assert main(["plot", "house", "--root", str(world), "--instr-id", ep.instr_id, "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    out2 = tmp_path / "plain.png"
    assert main(["plot", "house", "--root", str(world), "--scan", root.scans[1], "--out", str(out2)]) == 0
    assert out2.is_file()
    assert main(["plot", "house", "--root", str(world), "--instr-id", "nope_0", "--out", str(out2)]) == 2
    assert "nope_0" in capsys.readouterr().err
