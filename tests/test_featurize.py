"""MiniLM encoder, FeatureFile I/O, ViewText and ``data featurize`` on the tiny root."""

import gzip
import json
import pickle

import h5py
import numpy as np
import pytest
import torch

from textdreamer.cli import main
from textdreamer.data.features import FeatureFile, root_keys, write_features
from textdreamer.data.featurize import DENSE_WEIGHT, featurize
from textdreamer.data.root import DatasetRoot
from textdreamer.data.text_encoder import MiniLMEncoder, model_dir
from textdreamer.data.views import ViewText
from textdreamer.errors import DataError

TEXTS = [
    "a kitchen with a white fridge",
    "a bedroom with a bed and two pillows",
    "a blurry photo of a lamp",
    "stairs",
    "a living room with a couch a chair and a bed and a large window next to a fireplace",
]


@pytest.fixture(scope="session")
def minilm():
    """The shared frozen MiniLM (loaded once per process)."""
    return MiniLMEncoder()


class CountingEncoder:
    """Wraps the encoder and records every string it is asked to embed."""

    def __init__(self, enc):
        self.enc, self.seen, self.calls = enc, [], 0

    def encode(self, texts, **kw):
        self.calls += 1
        self.seen += list(texts)
        return self.enc.encode(texts, **kw)


def _unit(v):
    return v / np.linalg.norm(v)


# ---- encoder ----------------------------------------------------------------------------------
def test_encoder_matches_sentence_transformers(minilm):
    st = pytest.importorskip("sentence_transformers")
    ref = st.SentenceTransformer(str(model_dir()), device="cpu").encode(TEXTS, convert_to_numpy=True)
    got = minilm.encode(TEXTS)
    assert got.shape == (len(TEXTS), 384) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)


def test_encode_batching_keeps_order(minilm):
    full = minilm.encode(TEXTS)
    small = minilm.encode(TEXTS[::-1] + [TEXTS[0]], batch_size=2)
    np.testing.assert_allclose(small[:-1][::-1], full, atol=1e-5)
    np.testing.assert_array_equal(small[-1], small[len(TEXTS) - 1])  # identical strings, identical vectors
    assert minilm.encode([]).shape == (0, 384)
    assert MiniLMEncoder().model is minilm.model  # module-level cache: one load per process
    assert not minilm.model.training and not any(p.requires_grad for p in minilm.model.parameters())


def test_encode_tokens(minilm):
    hidden, mask = minilm.encode_tokens(TEXTS, max_len=32)
    n_tok = [len(x) for x in minilm.tokenizer(TEXTS)["input_ids"]]
    assert hidden.shape == (len(TEXTS), max(n_tok), 384) and mask.dtype == torch.bool
    assert mask.sum(1).tolist() == n_tok
    assert torch.all(hidden[~mask] == 0)
    pooled = torch.nn.functional.normalize(hidden.sum(1) / mask.sum(1, keepdim=True), dim=1)
    np.testing.assert_allclose(pooled.numpy(), minilm.encode(TEXTS), atol=1e-5)
    h8, m8 = minilm.encode_tokens(TEXTS, max_len=8)
    assert h8.shape[1] == 8 and m8.sum(1).max() == 8


# ---- FeatureFile ------------------------------------------------------------------------------
def test_feature_file_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    data = {f"s_{k}": rng.standard_normal((36, 8)).astype(np.float16) for k in "abc"}
    path = write_features(tmp_path / "f.hdf5", data.items(), {"name": "rand", "source": "test"})
    assert not (tmp_path / "f.hdf5.tmp").exists()
    ff = FeatureFile(path)
    assert ff.dim == 8 and ff.name == "rand" and ff.attrs["source"] == "test" and sorted(ff.keys()) == list(data)
    got = ff.get("s", "b")
    assert got.dtype == np.float32 and np.array_equal(got, data["s_b"].astype(np.float32))
    ff.validate(data)
    ff2 = pickle.loads(pickle.dumps(ff))
    assert np.array_equal(ff2.get("s", "a"), data["s_a"])
    mem = ff.preload()
    assert mem["s_c"].dtype == np.float16 and np.array_equal(ff.get("s", "c"), data["s_c"])
    with pytest.raises(DataError, match=r"f\.hdf5: s_z: no features"):
        ff.get("s", "z")
    with pytest.raises(DataError, match=r"f\.hdf5: s_y: missing"):
        ff.validate(["s_a", "s_y", "s_z"])


def test_feature_file_errors(tmp_path):
    with h5py.File(tmp_path / "bad.hdf5", "w") as f:  # a user's file without attrs, one bad shape
        f["s_a"] = np.zeros((36, 4), np.float32)
        f["s_b"] = np.zeros((35, 4), np.float32)
    ff = FeatureFile(tmp_path / "bad.hdf5")
    assert ff.dim == 4 and ff.name == "bad"
    with pytest.raises(DataError, match=r"bad\.hdf5: s_b: expected shape \[36, 4\], got \[35, 4\]"):
        ff.validate(["s_a", "s_b"])
    (tmp_path / "junk.hdf5").write_text("not hdf5")
    with pytest.raises(DataError, match="junk.hdf5: not a readable HDF5"):
        FeatureFile(tmp_path / "junk.hdf5")
    with pytest.raises(DataError, match="feature file not found"):
        FeatureFile(tmp_path / "none.hdf5")

    def broken():
        yield "s_a", np.zeros((36, 4))
        yield "s_b", np.zeros((36, 5))

    with pytest.raises(ValueError, match="s_b"):
        write_features(tmp_path / "w.hdf5", broken(), {"name": "w"})
    assert not any(p.name.startswith("w.hdf5") for p in tmp_path.iterdir())  # atomic: nothing left behind


# ---- ViewText ---------------------------------------------------------------------------------
def test_view_text(tiny_root):
    vt = ViewText(DatasetRoot(tiny_root))
    assert vt.global_caption("scanA", "a0", 1) == "a kitchen with a wooden table"
    dense = vt.dense_captions("scanA", "a0", 0)
    assert dense == [
        {"caption": "a white fridge", "obj_class": "fridge", "confidence": 0.87, "box": [10.0, 20.0, 200.0, 300.0]}
    ]
    assert vt.dense_captions("scanA", "a0", 1) == []
    bboxes = DatasetRoot(tiny_root).bboxes["scanA_a0"]
    oid, obj = next(iter(bboxes.items()))
    ix = obj["visible_pos"][1]
    objs = vt.objects("scanA", "a0", ix)
    assert (obj["name"].replace("#", " "), float(obj["bbox2d"][1][2] * obj["bbox2d"][1][3])) in objs
    assert all("#" not in n for n, _ in objs) and objs[0][0].startswith("kitchen ")
    v = vt.view("scanA", "a0", ix)
    assert v.global_caption == vt.global_caption("scanA", "a0", ix) and v.objects == objs
    with pytest.raises(DataError, match=r"scanA\.json\.gz: zz: viewpoint has no captions"):
        vt.global_caption("scanA", "zz", 0)
    with pytest.raises(DataError, match=r"REVERIE_BBoxes\.json: scanA_zz: viewpoint has no object entry"):
        vt.objects("scanA", "zz", 0)
    (tiny_root / "captions/langnav/r2r_blip_DETR_vis2text/scanB.json.gz").unlink()
    with pytest.raises(DataError, match=r"scanB\.json\.gz: scanB: captions file not found"):
        vt.dense_captions("scanB", "b0", 0)


# ---- featurize --------------------------------------------------------------------------------
def _add_weighted_view(root):
    """Give view a1/5 of scanA two dense captions with different confidences."""
    f = root / "captions/langnav/r2r_blip_DETR_vis2text/scanA.json.gz"
    caps = json.load(gzip.open(f))
    caps["a1"]["5"]["dense_cap"] = [
        {"obj_class": "oven", "coordinates": "0 0 10 10", "confidence": "0.9", "caption": "a black oven"},
        {"obj_class": "cup", "coordinates": "0 0 5 5", "confidence": "0.3", "caption": "a cup on a table"},
    ]
    with gzip.open(f, "wt") as fh:
        json.dump(caps, fh)
    return caps


def test_featurize_captions(tiny_root, minilm):
    caps = _add_weighted_view(tiny_root)
    root = DatasetRoot(tiny_root)
    enc = CountingEncoder(minilm)
    stats = featurize(root, "captions", encoder=enc, progress=False)
    expected = {
        v["global_cap"]
        for s in ("scanA", "scanB")
        for vps in [ViewText(root).scan_captions(s)]
        for views in vps.values()
        for v in views.values()
    }
    expected |= {
        d["caption"]
        for s in ("scanA", "scanB")
        for views in ViewText(root).scan_captions(s).values()
        for v in views.values()
        for d in v["dense_cap"]
    }
    assert enc.calls == 1 and len(enc.seen) == len(set(enc.seen)) and set(enc.seen) == expected
    assert stats.distinct_strings == len(expected) and stats.viewpoints == 10 and stats.empty_views == 0
    ff = FeatureFile(stats.path)
    assert stats.path == str(root.features_dir() / "captions.hdf5") and ff.dim == 384 and ff.name == "captions"
    ff.validate(root_keys(root))
    with h5py.File(stats.path) as f:
        assert f["scanA_a0"].dtype == np.float16 and f["scanA_a0"].shape == (36, 384)
    e = dict(zip(enc.seen, minilm.encode(enc.seen)))
    a1 = ff.get("scanA", "a1")
    np.testing.assert_allclose(np.linalg.norm(a1, axis=1), 1.0, atol=2e-3)
    g = caps["a1"]["5"]["global_cap"]
    want = _unit(e[g] + DENSE_WEIGHT * (0.9 * e["a black oven"] + 0.3 * e["a cup on a table"]) / 1.2)
    np.testing.assert_allclose(a1[5], want, atol=2e-3)
    np.testing.assert_allclose(a1[1], e[caps["a1"]["1"]["global_cap"]], atol=2e-3)  # no dense: e(global)
    d0 = caps["a1"]["0"]["dense_cap"][0]["caption"]
    np.testing.assert_allclose(a1[0], _unit(e[caps["a1"]["0"]["global_cap"]] + DENSE_WEIGHT * e[d0]), atol=2e-3)
    # identical texts give identical vectors: a0 and a1 are both kitchens with the same captions per view
    assert np.array_equal(ff.get("scanA", "a0")[7], a1[7])


def test_featurize_objects(tiny_root, minilm):
    root = DatasetRoot(tiny_root)
    enc = CountingEncoder(minilm)
    stats = featurize(root, "objects", encoder=enc, progress=False)
    names = {o["name"].replace("#", " ") for e in root.bboxes.values() for o in e.values()}
    assert len(enc.seen) == len(set(enc.seen)) and set(enc.seen) == names and "kitchen fridge" in names
    ff = FeatureFile(stats.path)
    vt = ViewText(root)
    e = dict(zip(enc.seen, minilm.encode(enc.seen)))
    n_empty = 0
    for key in root_keys(root):
        scan, vp = key.split("_")
        feats = ff.get(scan, vp)
        for ix in range(36):
            objs = vt.objects(scan, vp, ix)
            if not objs:
                n_empty += 1
                assert not feats[ix].any()
            else:
                want = _unit(sum(a * e[n] for n, a in objs))
                np.testing.assert_allclose(feats[ix], want, atol=2e-3)
    assert stats.empty_views == n_empty > 0


def test_featurize_cli(tiny_root, minilm, capsys, tmp_path):
    out = tmp_path / "obj.hdf5"
    assert (
        main(
            [
                "data",
                "featurize",
                "--root",
                str(tiny_root),
                "--source",
                "objects",
                "--out",
                str(out),
                "--batch-size",
                "4",
            ]
        )
        == 0
    )
    assert str(out) in capsys.readouterr().out
    assert sorted(FeatureFile(out).keys()) == sorted(root_keys(DatasetRoot(tiny_root)))


def test_featurize_bad_root(tiny_root, capsys):
    f = tiny_root / "captions/langnav/r2r_blip_DETR_vis2text/scanB.json.gz"
    caps = json.load(gzip.open(f))
    caps["b2"]["7"] = {"dense_cap": []}
    with gzip.open(f, "wt") as fh:
        json.dump(caps, fh)
    assert main(["data", "featurize", "--root", str(tiny_root), "--source", "captions"]) == 2
    err = capsys.readouterr().err.strip().split("\r")[-1].strip()  # after the cleared progress bar
    assert err == f"textdreamer: error: {f}: b2.7.global_cap: missing or not a string"
    assert not (tiny_root / "features" / "captions.hdf5").exists()
