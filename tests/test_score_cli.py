"""``textdreamer score`` in-process: JSON output, perfect scores, and one-line errors for bad input."""

from __future__ import annotations

import json

import pytest

from textdreamer.cli import main
from textdreamer.data.root import DatasetRoot
from textdreamer.errors import DataError
from textdreamer.eval.leaderboard import headed_trajectory, read_leaderboard, write_leaderboard

KEYS = ["TL", "NE", "SR", "OSR", "SPL", "nDTW", "sDTW", "CLS", "episodes"]


def shortest_preds(root_path, dataset="R2R", split="val_unseen") -> dict:
    root = DatasetRoot(root_path)
    out = {}
    for ep in root.episodes(dataset, split):
        g = root.graph(ep.scan)
        out[ep.instr_id] = headed_trajectory(g, g.shortest_path(ep.start, ep.goal), ep.heading)
    return out


def run(capsys, root, preds_file, *extra):
    rc = main(
        ["score", "--root", str(root), "--dataset", "R2R", "--split", "val_unseen", "--preds", str(preds_file), *extra]
    )
    out, err = capsys.readouterr()
    return rc, out, err


def write_raw(path, records):
    path.write_text(json.dumps(records))
    return path


@pytest.fixture
def preds(tiny_root):
    return shortest_preds(tiny_root)


def test_json_perfect(tiny_root, tmp_path, capsys, preds):
    f = tmp_path / "preds.json"
    write_leaderboard(f, preds)
    assert read_leaderboard(f) == preds
    rc, out, err = run(capsys, tiny_root, f, "--json")
    assert rc == 0 and err == ""
    s = json.loads(out)
    assert list(s) == KEYS and s["episodes"] == 3
    assert s["SR"] == s["OSR"] == s["SPL"] == 100.0 and s["NE"] == 0.0
    assert s["TL"] == pytest.approx((6 + 6 + 2 * 5**0.5) / 3, abs=1e-4)  # 6 m, 6 m, and b3 -> b2 -> b1 = 2 sqrt 5
    rc, out, _ = run(capsys, tiny_root, f)
    assert rc == 0 and "SPL" in out and "100.00" in out and "3 episodes" in out


def _one_line_error(rc, out, err, *needles):
    assert rc == 2 and out == ""
    assert err.startswith("textdreamer: error: ") and err.count("\n") == 1, err
    for n in needles:
        assert n in err, (n, err)


@pytest.mark.parametrize(
    "case, needle",
    [
        ("non_adjacent", "a0 -> a4 is neither a stay nor an edge"),
        ("unknown_vp", "viewpoint nowhere is not an included viewpoint"),
        ("excluded_vp", "viewpoint aX is not an included viewpoint"),
        ("wrong_start", "not at the episode start a0"),
        ("empty", "empty trajectory"),
    ],
)
def test_bad_trajectory(tiny_root, tmp_path, capsys, preds, case, needle):
    traj = {
        "non_adjacent": [["a0", 0, 0], ["a4", 0, 0], ["a5", 0, 0]],
        "unknown_vp": [["a0", 0, 0], ["nowhere", 0, 0]],
        "excluded_vp": [["a0", 0, 0], ["aX", 0, 0]],
        "wrong_start": [["a1", 0, 0], ["a2", 0, 0]],
        "empty": [],
    }[case]
    recs = [{"instr_id": i, "trajectory": traj if i == "4_0" else [list(s) for s in t]} for i, t in preds.items()]
    f = write_raw(tmp_path / "bad.json", recs)
    _one_line_error(*run(capsys, tiny_root, f, "--json"), str(f), "instr_id 4_0", needle)


def test_unknown_instr_id(tiny_root, tmp_path, capsys, preds):
    f = tmp_path / "preds.json"
    write_leaderboard(f, preds | {"99_0": [("a0", 0.0, 0.0)]})
    _one_line_error(*run(capsys, tiny_root, f), str(f), "instr_id 99_0", "not an episode of R2R val_unseen")


def test_missing_ids(tiny_root, tmp_path, capsys, preds):
    f = tmp_path / "preds.json"
    del preds["5_0"]
    write_leaderboard(f, preds)
    _one_line_error(*run(capsys, tiny_root, f, "--json"), str(f), "1 of 3", "5_0", "--allow-partial")
    rc, out, err = run(capsys, tiny_root, f, "--json", "--allow-partial")
    assert rc == 0 and json.loads(out)["episodes"] == 2 and json.loads(out)["SR"] == 100.0
    assert err.startswith("textdreamer: warning: ") and err.count("\n") == 1 and "5_0" in err


@pytest.mark.parametrize(
    "content, needles",
    [
        ('[{"instr_id": "4_0", "trajectory": [["a0", 0, 0]', ("malformed or truncated JSON",)),
        ('{"instr_id": "4_0"}', ("expected a list",)),
        ('[{"trajectory": []}]', ("[0].instr_id: missing",)),
        ('[{"instr_id": "4_0"}]', ("instr_id 4_0.trajectory: missing",)),
        (
            '[{"instr_id": "4_0", "trajectory": [["a0", "north", 0]]}]',
            ("instr_id 4_0.trajectory[0]", "str, number, number"),
        ),
        ('[{"instr_id": "4_0", "trajectory": [["a0", 0]]}]', ("instr_id 4_0.trajectory[0]",)),
        ('[{"instr_id": "4_0", "trajectory": [[7, 0, 0]]}]', ("instr_id 4_0.trajectory[0]",)),
        (
            '[{"instr_id": "4_0", "trajectory": []}, {"instr_id": "4_0", "trajectory": []}]',
            ("instr_id 4_0: duplicate",),
        ),
    ],
)
def test_malformed_file(tiny_root, tmp_path, capsys, content, needles):
    f = tmp_path / "broken.json"
    f.write_text(content)
    _one_line_error(*run(capsys, tiny_root, f), str(f), *needles)


def test_missing_file_and_split(tiny_root, tmp_path, capsys, preds):
    _one_line_error(*run(capsys, tiny_root, tmp_path / "absent.json"), "absent.json", "file not found")
    f = tmp_path / "preds.json"
    write_leaderboard(f, preds)
    rc = main(["score", "--root", str(tiny_root), "--dataset", "R4R", "--split", "val_unseen", "--preds", str(f)])
    _one_line_error(rc, *capsys.readouterr(), "R4R_val_unseen.json", "no such annotation file")
    rc = main(["score", "--root", str(tiny_root), "--split", "test", "--preds", str(f)])
    _one_line_error(rc, *capsys.readouterr(), "R2R_test.json", "cannot be scored")


def test_reverie_cli(tiny_root, tmp_path, capsys):
    f = tmp_path / "rev.json"
    write_leaderboard(f, shortest_preds(tiny_root, "REVERIE"))
    rc = main(["score", "--root", str(tiny_root), "--dataset", "REVERIE", "--preds", str(f), "--json"])
    out, err = capsys.readouterr()
    assert rc == 0 and err == "" and json.loads(out)["SR"] == 100.0 and json.loads(out)["SPL"] == 100.0


def test_read_leaderboard_rejects_nan(tmp_path):
    f = tmp_path / "nan.json"
    f.write_text('[{"instr_id": "4_0", "trajectory": [["a0", NaN, 0]]}]')
    with pytest.raises(DataError, match="instr_id 4_0"):
        read_leaderboard(f)
