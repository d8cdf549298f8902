"""Stored instruction encodings: hits read from HDF5, a fingerprint change re-encodes, a bad part is one line."""

import h5py
import pytest
import torch

from textdreamer.errors import DataError
from textdreamer.policy.instruction import InstructionCache, InstructionStore, instruction_cache, weights_fingerprint


class CountingEncoder:
    """Deterministic token states (one row per word) that count the texts they encode."""

    dim = 8

    def __init__(self, fingerprint: str = "enc-a", scale: float = 1.0):
        self.fingerprint, self.scale, self.calls = fingerprint, scale, 0

    def encode(self, texts):
        self.calls += len(texts)
        longest = max(len(t.split()) for t in texts)
        tok = torch.zeros(len(texts), longest, self.dim)
        mask = torch.zeros(len(texts), longest, dtype=torch.bool)
        for i, t in enumerate(texts):
            for j, w in enumerate(t.split()):
                tok[i, j] = self.scale * (sum(map(ord, w)) % 97) / 97 + torch.arange(self.dim) / 10
                mask[i, j] = True
        return tok, mask


ITEMS = [("1_0", "walk past the sofa"), ("1_1", "turn left at the kitchen and stop"), ("2_0", "go up the stairs")]


def test_second_cache_reads_the_store_and_encodes_nothing(tmp_path):
    first = instruction_cache(CountingEncoder(), tmp_path)
    first.add(ITEMS)
    assert first.encoded == 3 and len(first.store.parts()) == 1
    enc = CountingEncoder()
    second = instruction_cache(enc, tmp_path)
    second.add(ITEMS)
    assert enc.calls == 0 and second.encoded == 0
    a, ma = first.batch([i for i, _ in ITEMS], [t for _, t in ITEMS])
    b, mb = second.batch([i for i, _ in ITEMS], [t for _, t in ITEMS])
    assert torch.equal(a, b) and torch.equal(ma, mb)
    assert ma.sum(1).tolist() == [4, 7, 4]


def test_only_the_missing_ids_are_encoded_and_stored(tmp_path):
    instruction_cache(CountingEncoder(), tmp_path).add(ITEMS[:2])
    enc = CountingEncoder()
    cache = instruction_cache(enc, tmp_path)
    cache.add(ITEMS)
    assert enc.calls == 1 and len(cache.store.parts()) == 2


def test_fingerprint_change_reencodes(tmp_path):
    instruction_cache(CountingEncoder("enc-a"), tmp_path).add(ITEMS)
    enc = CountingEncoder("enc-b", scale=2.0)
    cache = instruction_cache(enc, tmp_path)
    cache.add(ITEMS)
    assert enc.calls == 3  # nothing of enc-a's store was read
    fresh = InstructionCache(CountingEncoder("enc-b", scale=2.0))
    fresh.add(ITEMS)
    text = [ITEMS[1][1]]
    assert torch.equal(cache.batch(["1_1"], text)[0], fresh.batch(["1_1"], text)[0])


def test_batch_time_misses_are_not_stored(tmp_path):
    cache = instruction_cache(CountingEncoder(), tmp_path)
    cache.batch(["custom"], ["walk to the red door"])
    assert cache.store.parts() == []


def test_bad_part_is_one_line_naming_the_file(tmp_path):
    cache = instruction_cache(CountingEncoder(), tmp_path)
    cache.store.path.mkdir(parents=True)
    bad = cache.store.path / "part-broken.h5"
    bad.write_bytes(b"not hdf5 at all")
    with pytest.raises(DataError) as err:
        cache.add(ITEMS)
    assert str(bad) in str(err.value) and "\n" not in str(err.value)


def test_part_of_another_encoder_is_rejected(tmp_path):
    store = InstructionStore(tmp_path / "s", "enc-a", 8)
    store.write({"1_0#x": torch.zeros(2, 8, dtype=torch.float16)})
    part = store.parts()[0]
    with h5py.File(part, "a") as f:
        f.attrs["fingerprint"] = "enc-z"
    with pytest.raises(DataError, match="fingerprint"):
        store.read({"1_0#x"})


def test_weights_fingerprint_sees_same_size_weight_changes(tmp_path):
    for name in ("a", "b"):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text("{}")
        (d / "model.safetensors").write_bytes(name.encode() * 100)
    assert weights_fingerprint(str(tmp_path / "a")) != weights_fingerprint(str(tmp_path / "b"))


def test_same_instr_id_of_another_dataset_gets_its_own_tokens(tmp_path):
    """R4R numbers its paths like R2R (``0_0``): with the store filled by one dataset, the other dataset's
    instruction of the same id must be encoded from its own text (keyed by instr_id alone, it was served
    the first text's tokens)."""
    r2r, r4r = [("0_0", "walk past the sofa")], [("0_0", "go up the stairs and wait by the door")]
    instruction_cache(CountingEncoder(), tmp_path).add(r2r)
    enc = CountingEncoder()
    cache = instruction_cache(enc, tmp_path)
    cache.add(r4r)
    assert enc.calls == 1
    own, mask = cache.batch(["0_0"], [r4r[0][1]])
    fresh = InstructionCache(CountingEncoder())
    assert torch.equal(own, fresh.batch(["0_0"], [r4r[0][1]])[0]) and int(mask.sum()) == 9
    assert int(cache.batch(["0_0"], [r2r[0][1]])[1].sum()) == 4  # both texts, side by side


def test_parts_keyed_by_instr_id_alone_are_not_read(tmp_path, capsys):
    """A part written before the text keys (bare instr_ids, no ``keys`` attribute) is ignored with one notice."""
    store = InstructionStore(tmp_path / "s", "enc-a", 8)
    store.write({"0_0#x": torch.zeros(2, 8, dtype=torch.float16)})
    with h5py.File(store.parts()[0], "a") as f:
        del f.attrs["keys"]
    assert store.read({"0_0#x"}) == {}
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "keyed by instr_id alone" in err and str(store.parts()[0]) in err
