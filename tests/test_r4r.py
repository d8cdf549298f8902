"""R4R generation (textdreamer.data.r4r): a hand-checked join on the tiny root, the work-dir overlay of
generated annotations, errors, and the real R2R data (skipped when absent)."""

import json
import math
import os
import stat

import pytest

from textdreamer.cli import main
from textdreamer.data.r4r import PATH_ID_BASE, make_r4r_split
from textdreamer.data.root import DatasetRoot, default_work_dir
from textdreamer.errors import ConfigError, DataError

# scanA is a 3x2 grid with 2 m spacing (tests/tinyroot.py):   a3 a4 a5
#                                                            a0 a1 a2
# scanB is a line b0-b1 (2 m), b1-b2 and b2-b3 (sqrt 5 m each, with stairs).
RECORDS = [
    {"path_id": 13, "scan": "scanB", "path": ["b1", "b2"], "heading": 0.0, "distance": 2.24, "instructions": ["S. "]},
    {
        "path_id": 10,
        "scan": "scanA",
        "path": ["a0", "a1", "a2"],
        "heading": 1.57,
        "distance": 4.0,
        "instructions": ["A1. ", "A2. "],
    },
    {
        "path_id": 11,
        "scan": "scanA",
        "path": ["a5", "a4", "a3"],
        "heading": 4.71,
        "distance": 4.0,
        "instructions": ["B. "],
    },
    {"path_id": 12, "scan": "scanA", "path": ["a1", "a4"], "heading": 0.0, "distance": 2.0, "instructions": ["C. "]},
]
S5 = math.sqrt(5.0)
# Worked by hand. Gaps (end of first -> start of second, metres): 13->13 sqrt5; 10->10 4, 10->11 2, 10->12 2;
# 11->10 2, 11->11 4, 11->12 4; 12->10 4, 12->11 2, 12->12 2. Kept at 3 m, scanB first (its record comes
# first in the file), then scanA first-major in file order.
EXPECTED = [  # (first, second, path, distance, instructions, shortest_path or [tied shortest paths])
    (13, 13, ["b1", "b2", "b1", "b2"], 2.24 + S5 + 2.24, ["S. S. "], ["b1", "b2"]),
    (10, 11, ["a0", "a1", "a2", "a5", "a4", "a3"], 10.0, ["A1. B. ", "A2. B. "], ["a0", "a3"]),
    (10, 12, ["a0", "a1", "a2", "a1", "a4"], 8.0, ["A1. C. ", "A2. C. "], [["a0", "a1", "a4"], ["a0", "a3", "a4"]]),
    (11, 10, ["a5", "a4", "a3", "a0", "a1", "a2"], 10.0, ["B. A1. ", "B. A2. "], ["a5", "a2"]),
    (12, 11, ["a1", "a4", "a5", "a4", "a3"], 8.0, ["C. B. "], [["a1", "a4", "a3"], ["a1", "a0", "a3"]]),
    (12, 12, ["a1", "a4", "a1", "a4"], 6.0, ["C. C. "], ["a1", "a4"]),
]


@pytest.fixture
def r2r_root(tiny_root):
    """The tiny root with the hand-made R2R val_seen records above."""
    (tiny_root / "annotations" / "R2R_val_seen.json").write_text(json.dumps(RECORDS))
    return tiny_root


def _read(path):
    return json.loads(open(path).read())


def test_hand_checked_join(r2r_root):
    root = DatasetRoot(r2r_root)
    stats = make_r4r_split(root, "val_seen")
    out = _read(stats.file)
    assert stats.file == str(r2r_root / "annotations" / "R4R_val_seen.json")  # writable root: work = root
    assert len(out) == len(EXPECTED)
    for k, (rec, (first, second, path, dist, instrs, sp)) in enumerate(zip(out, EXPECTED)):
        assert list(rec) == sorted(rec)
        assert rec["path_id"] == PATH_ID_BASE + k and (rec["first_path_id"], rec["second_path_id"]) == (first, second)
        assert rec["path"] == path and rec["instructions"] == instrs
        assert rec["shortest_path"] in (sp if isinstance(sp[0], list) else [sp])
        assert rec["distance"] == pytest.approx(dist)
        assert rec["shortest_path_distance"] == pytest.approx(root.graph(rec["scan"]).path_length(rec["shortest_path"]))
        assert rec["heading"] == next(r["heading"] for r in RECORDS if r["path_id"] == first)
    assert (stats.r2r_paths, stats.pairs, stats.filtered_distance, stats.paths, stats.instructions) == (4, 10, 4, 6, 9)
    assert (stats.self_joins, stats.revisiting, stats.min_steps, stats.max_steps) == (2, 4, 4, 6)
    assert stats.mean_steps == pytest.approx(5.0)


def test_threshold_is_inclusive(r2r_root):
    root = DatasetRoot(r2r_root)
    assert make_r4r_split(root, "val_seen", threshold=2.0).paths == 5  # the 2 m gaps stay, sqrt 5 goes
    assert make_r4r_split(root, "val_seen", threshold=1.99).paths == 0
    assert _read(r2r_root / "annotations" / "R4R_val_seen.json") == []


def test_loads_through_root_and_deterministic(r2r_root, capsys):
    assert main(["data", "make-r4r", "--root", str(r2r_root), "--splits", "val_seen"]) == 0
    assert "wrote 6 paths (9 instructions)" in capsys.readouterr().out
    f = r2r_root / "annotations" / "R4R_val_seen.json"
    first = f.read_bytes()
    assert main(["data", "make-r4r", "--root", str(r2r_root), "--splits", "val_seen"]) == 0
    assert f.read_bytes() == first
    root = DatasetRoot(r2r_root)
    assert "val_seen" in root.datasets()["R4R"]
    eps = root.episodes("R4R", "val_seen")  # validates every step as an edge
    assert [e.instr_id for e in eps][:4] == ["100000_0", "100001_0", "100001_1", "100002_0"]  # never R2R's ids
    assert eps[1].instruction == "A1. B." and eps[1].extra["first_path_id"] == 10


def test_max_per_split_subset(r2r_root):
    root = DatasetRoot(r2r_root)
    full = _read(make_r4r_split(root, "val_seen").file)
    a = _read(make_r4r_split(root, "val_seen", seed=3, max_paths=3).file)
    b = _read(make_r4r_split(root, "val_seen", seed=3, max_paths=3).file)
    assert a == b and len(a) == 3
    ids = [r["path_id"] for r in a]
    assert ids == sorted(ids) and all(r == full[r["path_id"] - PATH_ID_BASE] for r in a)
    assert _read(make_r4r_split(root, "val_seen", max_paths=100).file) == full


def test_work_dir_overlay(r2r_root, tmp_path):
    work = tmp_path / "work"
    root = DatasetRoot(r2r_root, work=work)
    stats = make_r4r_split(root, "val_seen")
    assert stats.file == str(work / "annotations" / "R4R_val_seen.json")
    assert not (r2r_root / "annotations" / "R4R_val_seen.json").exists()
    ds = DatasetRoot(r2r_root, work=work).datasets()
    assert ds["R4R"] == ["val_seen"] and ds["R2R"] == ["test", "train", "val_seen", "val_unseen"]
    assert len(DatasetRoot(r2r_root, work=work).episodes("R4R", "val_seen")) == 9
    # a work-dir file of the same name shadows the root's
    (work / "annotations" / "R2R_val_unseen.json").write_text(json.dumps(RECORDS[:1]))
    fresh = DatasetRoot(r2r_root, work=work)
    assert fresh.annotation_file("R2R", "val_unseen").parent == work / "annotations"
    assert [e.instr_id for e in fresh.episodes("R2R", "val_unseen")] == ["13_0"]
    assert fresh.annotation_file("R2R", "train") == r2r_root / "annotations" / "R2R_train.json"


def test_read_only_root_goes_to_work_dir(tmp_path, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    monkeypatch.setenv("TEXTDREAMER_WORK", str(tmp_path / "w"))
    os.chmod(ro, stat.S_IRUSR | stat.S_IXUSR)
    try:  # holds also when running as root, whom os.access lets write anywhere
        assert default_work_dir(ro) == tmp_path / "w" / "ro"
    finally:
        os.chmod(ro, stat.S_IRWXU)
    assert default_work_dir(ro) == ro


def test_errors(r2r_root, capsys):
    root = DatasetRoot(r2r_root)
    with pytest.raises(DataError, match=r"R2R_test.json: R2R test has no reference paths"):
        make_r4r_split(root, "test")
    with pytest.raises(ConfigError, match="--threshold"):
        make_r4r_split(root, "val_seen", threshold=float("nan"))
    with pytest.raises(ConfigError, match="--max-per-split"):
        make_r4r_split(root, "val_seen", max_paths=0)
    recs = [dict(r) for r in RECORDS]
    del recs[2]["distance"]
    (r2r_root / "annotations" / "R2R_val_seen.json").write_text(json.dumps(recs))
    assert main(["data", "make-r4r", "--root", str(r2r_root), "--splits", "val_seen"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "R2R_val_seen.json: path_id 11.distance: missing" in err
    recs[2]["distance"], recs[2]["path"] = 4.0, ["a5", "a3"]  # not an edge
    (r2r_root / "annotations" / "R2R_val_seen.json").write_text(json.dumps(recs))
    with pytest.raises(DataError, match="path_id 11: step a5 -> a3 is not an edge"):
        make_r4r_split(DatasetRoot(r2r_root), "val_seen")


def _independent_r4r_counts(real_root, split: str) -> tuple[int, int, int]:
    """(ordered pairs, joined paths, instructions) of R4R's join rules re-implemented on the raw files:
    a scan's graph from its connectivity JSON (included viewpoints, ``unobstructed`` edges weighted by
    the 3-D distance of the poses' positions), all-pairs shortest paths by scipy, every ordered pair of
    the split's R2R paths in a scan (a path with itself too) kept when the gap from the first's end to
    the second's start is <= 3 m, each kept pair giving len(a) * len(b) instructions."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import shortest_path

    by_scan: dict[str, list[dict]] = {}
    for rec in json.loads((real_root / "annotations" / f"R2R_{split}.json").read_text()):
        by_scan.setdefault(rec["scan"], []).append(rec)
    pairs = paths = instructions = 0
    for scan, recs in by_scan.items():
        nodes = json.loads((real_root / "connectivity" / f"{scan}_connectivity.json").read_text())
        kept = [n for n in nodes if n["included"]]
        index = {n["image_id"]: k for k, n in enumerate(kept)}
        pos = [(n["pose"][3], n["pose"][7], n["pose"][11]) for n in kept]
        rows, cols, metres = [], [], []
        for k, n in enumerate(kept):
            for j, free in enumerate(n["unobstructed"]):
                if free and nodes[j]["included"]:
                    other = index[nodes[j]["image_id"]]
                    rows.append(k)
                    cols.append(other)
                    metres.append(math.dist(pos[k], pos[other]))
        dist = shortest_path(csr_matrix((metres, (rows, cols)), shape=(len(kept), len(kept))))
        for a in recs:
            for b in recs:
                pairs += 1
                if dist[index[a["path"][-1]], index[b["path"][0]]] <= 3.0:
                    paths += 1
                    instructions += len(a["instructions"]) * len(b["instructions"])
    return pairs, paths, instructions


def test_real_r4r(real_root, tmp_path):
    """The counts are derived independently (:func:`_independent_r4r_counts`, the join rules written
    again on the raw files) and equal the generator's: val_seen 115 paths and 1,035 instructions, as
    the R4R README gives; val_unseen 5,026 paths and 45,234 instructions, against the README's 5,018
    and 45,162. The gap, 8 paths of 3 x 3 instructions (72), is not the threshold's floating-point
    edge (the nearest val_unseen gaps above 3 m are 3.00019 m, the nearest below 2.99995 m: both far
    from a rounding), nor the edges' direction (the connectivity files are symmetric: directed, either
    or both directions give the same graph), nor a 2-D distance (5,128 paths); it is taken to be a
    different R2R val_unseen or connectivity release than the one the README was counted on (not
    verifiable offline)."""
    from textdreamer.eval.scorer import score

    root = DatasetRoot(real_root, work=tmp_path)
    seen = make_r4r_split(root, "val_seen")
    assert (seen.pairs, seen.paths, seen.instructions, seen.filtered_distance) == (2384, 115, 1035, 2269)
    assert seen.mean_steps == pytest.approx(12.2173913043) and seen.mean_shortest_path_steps == 7.0
    assert (seen.pairs, seen.paths, seen.instructions) == _independent_r4r_counts(real_root, "val_seen")
    unseen = make_r4r_split(root, "val_unseen")
    assert (unseen.pairs, unseen.paths, unseen.instructions) == _independent_r4r_counts(real_root, "val_unseen")
    assert (unseen.paths, unseen.instructions) == (5026, 45234)  # the README: 5,018 and 45,162 (docstring)
    r2r = {r["path_id"]: r for r in _read(root.annotation_file("R2R", "val_unseen"))}
    for rec in _read(unseen.file)[::97]:
        g, a, b = root.graph(rec["scan"]), r2r[rec["first_path_id"]], r2r[rec["second_path_id"]]
        assert g.distance(a["path"][-1], b["path"][0]) <= 3.0
        assert rec["path"] == a["path"][:-1] + g.shortest_path(a["path"][-1], b["path"][0]) + b["path"][1:]
        assert len(rec["instructions"]) == len(a["instructions"]) * len(b["instructions"])
    eps = DatasetRoot(real_root, work=tmp_path).episodes("R4R", "val_seen")
    assert len(eps) == 1035
    summary, _ = score(
        root, "R4R", "val_seen", {e.instr_id: root.graph(e.scan).shortest_path(e.start, e.goal) for e in eps}
    )
    assert summary["SR"] == 100.0 and summary["nDTW"] < 100.0
    assert not any(p.name.startswith("R4R") for p in (real_root / "annotations").iterdir())
