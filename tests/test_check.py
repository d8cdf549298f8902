"""``textdreamer data check`` in-process on a good tiny root and on each kind of bad input."""

import gzip
import json

import h5py
import numpy as np
import pytest

from textdreamer.cli import main
from textdreamer.data.features import root_keys, write_features
from textdreamer.data.root import DatasetRoot

CAPS = "captions/langnav/r2r_blip_DETR_vis2text"


def _features(root, name="rand", skip=(), dim=8):
    keys = [k for k in root_keys(DatasetRoot(root)) if k not in skip]
    items = ((k, np.zeros((36, dim), np.float16)) for k in keys)
    return write_features(root / "features" / f"{name}.hdf5", items, {"name": name, "source": "test"})


def test_check_good_root(tiny_root, capsys):
    _features(tiny_root)
    assert main(["data", "check", "--root", str(tiny_root), "--captions"]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    for line in [
        "connectivity: 2 scans, 10 viewpoints, 10 edges",
        "R2R train: 2 scans, 8 viewpoints, 2 paths, 3 instructions",
        "R2R val_unseen: 2 scans, 7 viewpoints, 2 paths, 3 instructions",
        "R2R test: 1 scans, 1 viewpoints, 1 paths, 1 instructions",
        "REVERIE val_unseen: 1 scans, 4 viewpoints, 1 paths, 1 instructions",
        "objects: 10 viewpoints, 10 with objects, 10 with a visible object, 9 names",
        "captions: 2 files, 360 views, 9 distinct global captions, 120 dense captions",
        "10 keys, dim 8",
        "ok",
    ]:
        assert line in out
    assert main(["data", "check", "--root", str(tiny_root), "--features", "rand"]) == 0
    assert "contents not parsed" in capsys.readouterr().out


def _truncate(path, n=40):
    path.write_text(path.read_text()[:n])


def _edit_json(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def _truncate_captions(root):
    f = root / CAPS / "scanA.json.gz"
    text = gzip.open(f, "rt").read()
    with gzip.open(f, "wt") as fh:
        fh.write(text[: len(text) // 2])


def _bad_shape(root):
    keys = root_keys(DatasetRoot(root))
    (root / "features").mkdir()
    with h5py.File(root / "features" / "rand.hdf5", "w") as f:
        f.attrs["dim"] = 8
        for k in keys:
            f[k] = np.zeros((35 if k == "scanB_b1" else 36, 8), np.float16)


def _junk_features(root):
    (root / "features").mkdir()
    (root / "features" / "rand.hdf5").write_text("not an HDF5 file")


def _drop_captions_viewpoint(root):
    f = root / CAPS / "scanA.json.gz"
    caps = json.load(gzip.open(f))
    del caps["a2"]
    with gzip.open(f, "wt") as fh:
        json.dump(caps, fh)


def _bad_box(data):
    data["scanA_a0"][next(iter(data["scanA_a0"]))]["bbox2d"][0] = [1, 2, 3]


BAD = {
    "truncated annotations": (
        lambda r: _truncate(r / "annotations/R2R_val_seen.json"),
        [],
        "R2R_val_seen.json: line 1 column 41: malformed or truncated JSON",
    ),
    "malformed connectivity": (
        lambda r: _truncate(r / "connectivity/scanB_connectivity.json", 100),
        [],
        "scanB_connectivity.json: line 1 column ",
    ),
    "truncated bboxes": (
        lambda r: _truncate(r / "objects/REVERIE_BBoxes.json", 200),
        [],
        "REVERIE_BBoxes.json: line 1 column ",
    ),
    "malformed box": (
        lambda r: _edit_json(r / "objects/REVERIE_BBoxes.json", _bad_box),
        [],
        "REVERIE_BBoxes.json: scanA_a0.",
    ),
    "bbox of an unknown viewpoint": (
        lambda r: _edit_json(r / "objects/REVERIE_BBoxes.json", lambda d: d.update(scanA_zz={})),
        [],
        "REVERIE_BBoxes.json: scanA_zz: not an included viewpoint",
    ),
    "truncated captions": (_truncate_captions, ["--captions"], "scanA.json.gz: line 1 column"),
    "captions without a viewpoint": (
        _drop_captions_viewpoint,
        ["--captions"],
        "scanA.json.gz: a2: viewpoint has no captions",
    ),
    "missing captions file": (
        lambda r: (r / CAPS / "scanB.json.gz").unlink(),
        [],
        "scanB.json.gz: scanB: captions file not found",
    ),
    "scan without a graph": (
        lambda r: (r / "connectivity/scanB_connectivity.json").unlink(),
        [],
        "scanB_connectivity.json: scanB: scan has no connectivity graph",
    ),
    "annotation scan without a graph": (
        lambda r: _edit_json(r / "annotations/R2R_train.json", lambda d: d[1].update(scan="scanZ")),
        [],
        "R2R_train.json: path_id 2: scan scanZ has no connectivity graph",
    ),
    "path viewpoint not in scan": (
        lambda r: _edit_json(r / "annotations/R2R_val_unseen.json", lambda d: d[1]["path"].append("zz")),
        [],
        "R2R_val_unseen.json: path_id 5: viewpoint zz is not an included viewpoint of scan scanB",
    ),
    "excluded viewpoint in path": (
        lambda r: _edit_json(r / "annotations/R2R_train.json", lambda d: d[0]["path"].append("aX")),
        [],
        "R2R_train.json: path_id 1: viewpoint aX is not an included viewpoint",
    ),
    "non-edge step": (
        lambda r: _edit_json(r / "annotations/REVERIE_val_unseen.json", lambda d: d[0].update(path=["a0", "a4"])),
        [],
        "REVERIE_val_unseen.json: path_id 4_",
    ),
    "feature file missing a key": (lambda r: _features(r, skip={"scanB_b3"}), [], "rand.hdf5: scanB_b3: missing"),
    "feature file not HDF5": (_junk_features, [], "rand.hdf5: not a readable HDF5 file"),
    "feature wrong shape": (_bad_shape, [], "rand.hdf5: scanB_b1: expected shape [36, 8], got [35, 8]"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_check_bad_input(tiny_root, capsys, case):
    mutate, flags, message = BAD[case]
    mutate(tiny_root)
    assert main(["data", "check", "--root", str(tiny_root), *flags]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("textdreamer: error: ")
    assert message in err, err


def test_check_unknown_feature_name(tiny_root, capsys):
    assert main(["data", "check", "--root", str(tiny_root), "--features", "nope"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "nope.hdf5: feature file not found" in err


def test_check_real_data(real_root, capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("TEXTDREAMER_WORK", str(tmp_path))  # the real root's own files only
    assert main(["data", "check", "--root", str(real_root)]) == 0
    out = capsys.readouterr().out
    assert "connectivity: 90 scans, 10567 viewpoints" in out
    assert "R2R val_unseen: 11 scans, 749 viewpoints, 783 paths, 2349 instructions" in out
    assert "R2R train: 61 scans, 5626 viewpoints, 4675 paths, 14039 instructions" in out
    assert "objects: 10567 viewpoints, 8182 with objects" in out and out.rstrip().endswith("ok")
