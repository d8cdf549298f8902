"""The brains: trainable parts, frozen LM, encode/generate, stage-1 training, checkpoints, embedding cache."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from textdreamer.brains.backbone import load_backbone
from textdreamer.brains.brain import ImaginationBrain, StateEstimationBrain, make_brain
from textdreamer.brains.cache import EmbeddingCache, Query
from textdreamer.brains.inputs import Observer, Sample
from textdreamer.brains.testing import save_tiny_instructblip
from textdreamer.brains.trained import load_brain
from textdreamer.cli import main
from textdreamer.config import load_config
from textdreamer.data.features import FeatureFile
from textdreamer.errors import ConfigError
from textdreamer.train.brain_trainer import train_brain
from textdreamer.train.lm_trainer import pretrain_lm
from tinyroot import labelled_tiny_root

TRAINABLE = (
    "query_tokens",
    "qformer.",
    "language_projection.",
    "view_proj.",
    "view_norm.",
    "view_dir_embed.",
    "visual_gate",
)
DIM = 16


def _quiet(*_):
    pass


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def setup(tmp_path_factory, one_thread):
    """Tiny root with random view features, both label kinds, and a tiny T5 pretrained on its train text."""
    base = tmp_path_factory.mktemp("brains")
    root = labelled_tiny_root(base / "root", DIM)
    lm = base / "lm"
    pretrain_lm(root, "R2R", load_config("tiny", ["lm.steps=100", "lm.dropout=0.0"]).lm, lm, log=_quiet)
    return root, lm


def _cfg(*ov):
    return load_config("tiny", list(ov)).brain


def _batch(root, n=3):
    obs = Observer(root, FeatureFile(root.feature_file()))
    ep = root.episodes("R2R", "train")[0]
    return obs, obs.batch(
        [Sample(ep.instruction, ep.scan, vp, 0.3 * i, "left: a kitchen") for i, vp in enumerate(ep.path[:n])]
    )


def test_only_qformer_queries_projections_train(setup):
    root, lm = setup
    brain = make_brain("state", load_backbone(lm), _cfg(), DIM)
    assert isinstance(brain, StateEstimationBrain)
    names = {n for n, p in brain.named_parameters() if p.requires_grad}
    assert names and all(n.startswith(TRAINABLE) for n in names)
    assert all(not p.requires_grad for p in brain.lm.parameters())
    brain.train()
    assert not brain.lm.training and brain.qformer.training
    assert set(brain.trainable_state_dict()) == {n for n, _ in brain.named_parameters() if not n.startswith("lm.")}


def test_encode_generate_shapes(setup):
    root, lm = setup
    brain = make_brain("imagination", load_backbone(lm), _cfg(), DIM).eval()
    assert isinstance(brain, ImaginationBrain)
    _, inp = _batch(root)
    hidden, mask = brain.encode(inp)
    assert hidden.shape[:2] == mask.shape and hidden.shape[0] == 3 and hidden.shape[2] == 32
    assert (mask[:, :4] == 1).all()  # the 4 query positions come first
    assert hidden.shape[1] == 4 + brain._prompt_ids(inp)[0].shape[1]
    texts = brain.generate(inp, max_new_tokens=4)
    assert len(texts) == 3 and all(isinstance(t, str) for t in texts)
    # The imagination prompt names the candidate directions; the state prompt does not.
    assert "Candidates: left, ahead" in brain.prompt_parts("x", ["left", "ahead"])[2]


def test_generated_texts_are_as_long_as_the_labels_unless_told(setup, monkeypatch):
    """brain.max_new_tokens 0 (every preset): greedy decoding may write max_target_tokens, the labels'
    length the brain learnt; a set length (a stored brain's 48) or the caller's wins."""
    root, lm = setup
    _, inp = _batch(root)
    asked: list[int] = []

    def generate(**kw):
        asked.append(kw["max_new_tokens"])
        return torch.zeros(3, 1, dtype=torch.long)

    for over, call, want in (((), None, 48), (("brain.max_new_tokens=20",), None, 20), ((), 4, 4)):
        cfg = _cfg(*over)
        assert cfg.max_target_tokens == 48
        brain = make_brain("imagination", load_backbone(lm), cfg, DIM).eval()
        monkeypatch.setattr(brain.lm, "generate", generate)
        brain.generate(inp, max_new_tokens=call)
        assert asked[-1] == want
    assert load_config("paper", []).brain.max_new_tokens == 0 and load_config("cpu", []).brain.max_new_tokens == 0


def test_prompt_token_ids_are_memoised_per_text_and_budget(setup):
    """The memoised ids equal a fresh tokenization, for a changed budget too (no stale entry)."""
    root, lm = setup
    brain = make_brain("imagination", load_backbone(lm), _cfg(), DIM).eval()
    _, inp = _batch(root)
    inp.candidates = [["left", "ahead"]] * len(inp)
    first = [t.clone() for t in (*brain._prompt_ids(inp), *brain._qformer_ids(inp))]
    again = (*brain._prompt_ids(inp), *brain._qformer_ids(inp))
    fresh = [brain._prompt_row(i, c) for i, c in zip(inp.instructions, inp.candidates)]
    assert all(torch.equal(a, b) for a, b in zip(first, again))
    assert [r[: int(m.sum())] for r, m in zip(first[0].tolist(), first[1])] == fresh
    n = brain.cfg.max_instruction_tokens
    q = [ids[:n] for ids in brain.qformer_tokenizer(list(inp.instructions))["input_ids"]]
    assert [r[: int(m.sum())] for r, m in zip(first[2].tolist(), first[3])] == q
    brain.cfg.max_prompt_tokens, brain.cfg.max_instruction_tokens = 12, 5
    cut = brain._prompt_ids(inp)
    assert cut[0].shape[1] == 12 and [r[:12] for r in cut[0].tolist()] == [
        brain._prompt_row(i, c) for i, c in zip(inp.instructions, inp.candidates)
    ]
    assert brain._qformer_ids(inp)[0].shape[1] == 5


def test_zero_visual_ignores_views(setup):
    root, lm = setup
    brain = make_brain("state", load_backbone(lm), _cfg("brain.zero_visual=true"), DIM).eval()
    _, inp = _batch(root)
    a = brain.encode(inp)[0]
    inp.views = torch.randn_like(inp.views)
    assert torch.equal(a, brain.encode(inp)[0])


def test_candidate_view_markers(setup):
    root, lm = setup
    obs, inp = _batch(root)
    ep = root.episodes("R2R", "train")[0]
    g = root.graph(ep.scan)
    # each candidate's view carries 1 + the index of its direction word; every other view 0
    from textdreamer.brains.directions import DIRECTIONS, candidates, snap_heading

    cands = candidates(g, ep.path[0], snap_heading(0.0))
    want = {g.candidate_view(ep.path[0], nb): 1 + DIRECTIONS.index(w) for nb, w in cands}
    assert {i: int(v) for i, v in enumerate(inp.view_dirs[0]) if v} == want and len(want) > 0
    brain = make_brain("imagination", load_backbone(lm), _cfg("brain.candidate_views=true"), DIM).eval()
    assert (
        brain.view_dir_embed is not None
        and make_brain("imagination", load_backbone(lm), _cfg(), DIM).view_dir_embed is None
    )
    a = brain.encode(inp)[0]
    inp.view_dirs = torch.zeros_like(inp.view_dirs)
    assert not torch.allclose(a, brain.encode(inp)[0])  # the markers reach the encoder states
    blind = make_brain(
        "imagination", load_backbone(lm), _cfg("brain.candidate_views=true", "brain.zero_visual=true"), DIM
    ).eval()
    b = blind.encode(inp)[0]
    inp.view_dirs = obs.batch([Sample(ep.instruction, ep.scan, ep.path[0], 0.0)]).view_dirs.expand(3, -1).clone()
    assert torch.equal(b, blind.encode(inp)[0])  # the blind twin sees no markers either


def test_visual_gate_starts_blind_and_opens(setup):
    """brain.visual_gate: at g = 0 the views do not matter (the blind twin); one step opens the gate."""
    root, lm = setup
    brain = make_brain(
        "imagination", load_backbone(lm), _cfg("brain.visual_gate=true", "brain.qformer_dropout=0.0"), DIM
    )
    assert (
        brain.visual_gate is not None and brain.visual_gate.requires_grad and float(brain.visual_gate.detach()) == 0.0
    )
    _, inp = _batch(root)
    brain.eval()
    a = brain.encode(inp)[0]
    views = inp.views
    inp.views = torch.randn_like(views)
    assert torch.equal(a, brain.encode(inp)[0])
    inp.views = views
    brain.train()
    brain(inp).backward()
    assert brain.visual_gate.grad is not None and float(brain.visual_gate.grad.abs()) > 0
    torch.optim.SGD([brain.visual_gate], lr=1.0).step()
    brain.eval()
    b = brain.encode(inp)[0]
    inp.views = torch.randn_like(views)
    assert not torch.allclose(b, brain.encode(inp)[0])  # the open gate lets the views in


def test_loss_decreases(setup):
    root, lm = setup
    brain = make_brain("imagination", load_backbone(lm), _cfg(), DIM)
    _, inp = _batch(root, 4)
    opt = torch.optim.AdamW([p for p in brain.parameters() if p.requires_grad], lr=1e-2)
    losses = []
    for _ in range(30):
        loss = brain(inp)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0] and max(losses[-5:]) < min(losses[:5])


def test_train_cli_lm_bit_identical_and_checkpoint(setup, tmp_path):
    root, lm = setup
    before = load_file(str(lm / "model.safetensors"))
    out = tmp_path / "brain"
    rc = main(
        [
            "brain",
            "train",
            "--brain",
            "state",
            "--root",
            str(root.path),
            "--dataset",
            "R2R",
            "--lm",
            str(lm),
            "--config",
            "tiny",
            "--out",
            str(out),
            "brain.steps=20",
        ]
    )
    assert rc == 0
    brain, meta = load_brain(out)
    for k, v in brain.lm.state_dict().items():  # the LM did not move
        key = k if k in before else None
        if key is not None:
            assert torch.equal(v, before[key]), k
    assert load_file(str(lm / "model.safetensors")).keys() == before.keys()
    saved = load_file(str(out / meta["best"]["file"]))
    assert saved and all(k.startswith(TRAINABLE) for k in saved)
    assert {p.suffix for p in out.rglob("*") if p.is_file()} <= {".json", ".safetensors", ".jsonl", ".lock"}
    assert meta["step"] == 20 and meta["best"]["val_tokens"] > 0
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    vals = [r for r in lines if "val_loss" in r]
    assert [r["step"] for r in vals] == [10, 20]
    # the best checkpoint is the validation of the lowest loss, with that validation's metrics
    best = {k: v for k, v in min(vals, key=lambda r: r["val_loss"]).items() if k != "val_s"}  # val_s: its time
    assert {k: meta["best"][k] for k in best} == best and meta["best"]["file"].endswith(
        f"best_{best['step']:07d}/model.safetensors"
    )
    with pytest.raises(ConfigError, match="--resume"):
        train_brain("state", root, "R2R", lm, _cfg("brain.steps=20"), out, log=_quiet)


def test_resume_matches_uninterrupted(setup, tmp_path, monkeypatch):
    from textdreamer.train.loop import TrainLoop

    root, lm = setup
    full = train_brain("imagination", root, "R2R", lm, _cfg("brain.steps=20"), tmp_path / "full", log=_quiet)
    # Interrupted at step 10: the first run is configured identically but stopped by a raised error.
    orig = TrainLoop.save

    def stop_after(self, *a, **k):
        orig(self, *a, **k)
        raise KeyboardInterrupt

    monkeypatch.setattr(TrainLoop, "save", stop_after)
    with pytest.raises(KeyboardInterrupt):
        train_brain("imagination", root, "R2R", lm, _cfg("brain.steps=20"), tmp_path / "part", log=_quiet)
    monkeypatch.setattr(TrainLoop, "save", orig)
    assert json.loads((tmp_path / "part" / "state.json").read_text())["step"] == 10
    res = train_brain(
        "imagination", root, "R2R", lm, _cfg("brain.steps=20"), tmp_path / "part", resume=True, log=_quiet
    )
    a = load_file(str(tmp_path / "full" / full["checkpoint"] / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / res["checkpoint"] / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_instructblip_backbone_starts_from_its_qformer(setup, tmp_path):
    root, _ = setup
    d = save_tiny_instructblip(tmp_path / "ib")
    bb = load_backbone(d)
    brain = make_brain("state", bb, _cfg(), DIM)
    assert brain.num_queries == 4 and brain.view_proj.out_features == 24
    assert torch.equal(brain.query_tokens.detach(), bb.qformer_init.query_tokens)
    q = bb.qformer_init.qformer["encoder.layer.0.attention.attention.query.weight"]
    assert torch.equal(brain.qformer.encoder.layer[0].attention.attention.query.weight.detach(), q)
    assert torch.equal(brain.language_projection.weight.detach(), bb.qformer_init.language_projection["weight"])
    _, inp = _batch(root)
    loss = brain(inp)
    loss.backward()
    assert torch.isfinite(loss) and brain.query_tokens.grad is not None


def _cached_brain(setup, out: Path, steps: int):
    """A state brain trained ``steps`` steps into ``out``, its observer, the first train episode and
    one cache query per viewpoint of its path."""
    root, lm = setup
    train_brain("state", root, "R2R", lm, _cfg(f"brain.steps={steps}"), out, log=_quiet)
    brain, _ = load_brain(out)
    ep = root.episodes("R2R", "train")[0]
    qs = [Query(ep.instr_id, ep.instruction, ep.scan, vp, 0.1) for vp in ep.path]
    return brain, Observer(root, FeatureFile(root.feature_file())), ep, qs


def test_embedding_cache_hits_identical(setup, tmp_path):
    root, _ = setup
    brain, obs, ep, qs = _cached_brain(setup, tmp_path / "b", 10)
    path = tmp_path / "cache.h5"
    with EmbeddingCache(path, brain, obs, mode="a") as cache:
        first = cache.get(qs)
        assert (cache.hits, cache.misses) == (0, len(qs))
        again = cache.get(qs[:2] + [Query(ep.instr_id, ep.instruction, ep.scan, ep.path[0], 0.2)])  # same 30-deg bin
        assert (cache.hits, cache.misses) == (3, len(qs))
        assert torch.equal(again[0], first[0]) and torch.equal(again[2], first[0])
        with pytest.raises(ConfigError, match="another process"):
            EmbeddingCache(path, brain, obs, mode="a")
        n = cache.fill(root.episodes("R2R", "train"), k_hops=1, progress=False)
        assert n > 0 and len(cache) >= n and cache.fill(root.episodes("R2R", "train"), 1, progress=False) == 0
    # The cached value is the (storage-rounded) encoder output of the same input.
    direct = brain.encode(obs.batch([Sample(ep.instruction, ep.scan, ep.path[1], 0.1)]))[0][0]
    assert torch.allclose(first[1], direct[: len(first[1])], atol=1e-2)
    rc = main(
        [
            "brain",
            "cache",
            "--brain",
            str(tmp_path / "b"),
            "--root",
            str(root.path),
            "--dataset",
            "R2R",
            "--split",
            "val_unseen",
            "--out",
            str(path),
        ]
    )
    assert rc == 0
    with EmbeddingCache(path, brain, obs, mode="r") as reader:
        got = reader.get(qs)
        assert reader.hits == len(qs) and reader.misses == 0
        assert all(torch.equal(a, b) for a, b in zip(got, first))
        hidden, mask = reader.get_batch(qs)
        assert hidden.shape[0] == len(qs) and mask.sum(1).tolist() == [len(g) for g in got]


def test_embedding_cache_keys_hold_the_instruction_text(setup, tmp_path, capsys):
    """R4R's ``0_0`` is not R2R's ``0_0``: a query of the same instr_id with another text is a miss and
    gets its own states (keyed by instr_id alone it was served the first text's); entries written with
    keys of instr_id alone are not read, with one notice."""
    brain, obs, ep, qs = _cached_brain(setup, tmp_path / "b", 4)
    other = "Go up the stairs, then wait by the blue door."
    twins = [Query(q.instr_id, other, q.scan, q.viewpoint, q.heading) for q in qs]
    path = tmp_path / "cache.h5"
    with EmbeddingCache(path, brain, obs, mode="a") as cache:
        first = cache.get(qs)
        second = cache.get(twins)
        assert (cache.hits, cache.misses) == (0, 2 * len(qs))
        direct = brain.encode(obs.batch([Sample(other, q.scan, q.viewpoint, q.heading) for q in twins[:1]]))[0][0]
        assert torch.allclose(second[0], direct[: len(second[0])], atol=1e-2)
        assert not torch.allclose(first[0][-4:], second[0][-4:], atol=1e-2)  # (same length: the prompt's end differs)
    with h5py.File(path, "a") as f:  # the file as written before the text keys: bare instr_ids
        part = f[f"{brain.digest}/@packed/000000"]
        keys = [k.split("#", 1)[0] + "/" + k.split("/", 1)[1] for k in part["keys"].asstr()[()]]
        del part["keys"]
        part["keys"] = np.array(keys, dtype=h5py.string_dtype())
        del f[f"{brain.digest}/@packed/000001"]
    capsys.readouterr()
    with EmbeddingCache(path, brain, obs, mode="r") as r:
        got = r.get(twins)
        assert (r.hits, r.misses) == (0, len(qs)) and r.old_keys == len(qs)
        assert all(torch.equal(a, b) for a, b in zip(got, second))
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "keyed by instr_id alone" in err and str(path) in err


def test_pooled_cache_holds_the_states_the_policy_pools(setup, tmp_path, capsys):
    """``pool=P`` keeps each entry pooled into P segments in a group of its own: pooling it again (what
    ATDInjection does with policy.brain_tokens = P) changes nothing, and it matches pooling the unpooled
    entry; BrainSource reads that group for policy.brain_tokens = P."""
    from textdreamer.agents.brain_source import BrainSource
    from textdreamer.brains.cache import pool_tokens

    root, _ = setup
    brain, obs, ep, qs = _cached_brain(setup, tmp_path / "b", 5)
    path, plain_path = tmp_path / "cache.h5", tmp_path / "plain.h5"
    with EmbeddingCache(plain_path, brain, obs, mode="a") as plain:
        full = plain.get(qs)
    with EmbeddingCache(path, brain, obs, mode="a", pool=4) as pooled:
        got = pooled.get(qs)
        assert pooled.misses == len(qs) and len(pooled) == len(qs)
    for f, g in zip(full, got):
        assert g.shape == (4, f.shape[1])
        again, mask = pool_tokens(g[None], torch.ones(1, 4, dtype=torch.bool), 4)
        assert torch.equal(again[0], g) and mask.all()
        want = pool_tokens(f[None], torch.ones(1, len(f), dtype=torch.bool), 4)[0][0]
        assert torch.allclose(g, want, atol=1e-2)
    pc = load_config(
        "tiny",
        [
            "policy.brains=state",
            f"policy.state_brain={tmp_path / 'b'}",
            f"policy.brain_cache={path}",
            "policy.brain_tokens=4",
        ],
    ).policy
    source = BrainSource(pc, root, FeatureFile(root.feature_file()))
    hidden, mask = source._states("state", qs)
    assert source.stats()["state"]["misses"] == 0 and torch.equal(hidden, torch.stack(got)) and mask.all()
    source.close()
    args = ["brain", "cache", "--brain", str(tmp_path / "b"), "--root", str(root.path), "--dataset", "R2R"]
    capsys.readouterr()
    assert main([*args, "--split", "val_seen", "--out", str(path), "--pool", "4"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["pool"] == 4
    # unpooled entries serve a pooled reader (pooled on read): no miss, the values of the pooled entries
    with EmbeddingCache(plain_path, brain, obs, mode="r", pool=4) as reader:
        assert len(reader) == 0  # the unpooled entries are not its own
        served = reader.get(qs)
        assert (reader.hits, reader.misses) == (len(qs), 0)
    assert all(torch.allclose(a, b, atol=1e-2) for a, b in zip(served, got))


def test_explain_prints_text_and_label(setup, tmp_path, capsys):
    root, lm = setup
    train_brain("imagination", root, "R2R", lm, _cfg("brain.steps=10"), tmp_path / "b", log=_quiet)
    capsys.readouterr()
    ep = root.episodes("R2R", "train")[0]
    explain = ["brain", "explain", "--brain", str(tmp_path / "b"), "--root", str(root.path), "--dataset", "R2R"]
    rc = main([*explain, "--instr-id", ep.instr_id, "--step", "1"])
    out = capsys.readouterr().out
    assert rc == 0 and "imagination brain:" in out and f"label:{' ' * 13}ahead:" in out
    step = next(line for line in out.splitlines() if line.startswith("step 1 at "))  # by room, then the id
    assert step.startswith(f"step 1 at kitchen ({ep.path[1]}), viewpoint {ep.path[1]} (heading ")
    cands = next(line for line in out.splitlines() if line.startswith("candidates:"))
    assert re.fullmatch(r"candidates: +(\w+ → [a-z ]+ \([a-z]\d\)(, )?)+", cands)
    rc = main([*explain, "--instr-id", "nope_0"])
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("textdreamer")]  # (not the bars)
    assert rc == 2 and len(err) == 1 and err[0].startswith("textdreamer: error: "), err
    assert err[0].endswith("annotations: nope_0: no R2R episode with this instr_id"), err


def test_embedding_cache_memory_is_bounded(setup, tmp_path):
    root, lm = setup
    train_brain("state", root, "R2R", lm, _cfg("brain.steps=2", "brain.eval_every=2"), tmp_path / "b", log=_quiet)
    brain, _ = load_brain(tmp_path / "b")
    obs = Observer(root, FeatureFile(root.feature_file()))
    ep = root.episodes("R2R", "train")[0]
    qs = [Query(ep.instr_id, ep.instruction, ep.scan, vp, 0.1) for vp in ep.path]
    with EmbeddingCache(tmp_path / "c.h5", brain, obs, mode="r", mem_limit=2) as reader:  # no file: memory only
        first = reader.get(qs)
        assert len(reader.mem) == 2 and first[0].dtype == torch.float32
        again = reader.get(qs)  # evicted entries are encoded again: the same values
        assert all(torch.equal(a, b) for a, b in zip(first, again))
        assert len(reader.slots.pages) == 1 and len(reader.slots.free_slots) == reader.slots.page - 2  # slots reused
        # hits and misses in one call with a limit below the batch: no returned entry is overwritten
        reader.mem_limit = 1
        mixed = reader.get(qs[-1:] + qs[:2] + qs[-1:])
        assert all(torch.equal(a, b) for a, b in zip(mixed, [first[-1], *first[:2], first[-1]]))
    with EmbeddingCache(tmp_path / "w.h5", brain, obs, mode="a") as writer:  # the writer keeps nothing it wrote
        wrote = writer.get(qs)
        assert len(writer.mem) == 0 and all(torch.equal(a, b) for a, b in zip(wrote, first))


def test_embedding_cache_packed_parts_legacy_and_two_brains(setup, tmp_path):
    """Reads the per-key layout of earlier files; an interrupted part (no keys) is never read and the
    writer drops it; two brains in one file never read each other's entries."""
    root, lm = setup
    for kind in ("state", "imagination"):
        train_brain(kind, root, "R2R", lm, _cfg("brain.steps=2", "brain.eval_every=2"), tmp_path / kind, log=_quiet)
    state, _ = load_brain(tmp_path / "state")
    imagine, _ = load_brain(tmp_path / "imagination")
    obs = Observer(root, FeatureFile(root.feature_file()))
    ep = root.episodes("R2R", "train")[0]
    qs = [Query(ep.instr_id, ep.instruction, ep.scan, vp, 0.1) for vp in ep.path]
    path = tmp_path / "shared.h5"
    with EmbeddingCache(path, state, obs, mode="a") as w:
        want = w.get(qs)
    with h5py.File(path, "a") as f:  # an entry in the per-key layout, and a part cut before its keys
        f.create_dataset(
            Query(ep.instr_id, ep.instruction, ep.scan, ep.path[0], 3.0).path(state.digest),
            data=np.ones((3, want[0].shape[1]), np.float16),
        )
        f[f"{state.digest}/@packed/000001/rows"] = np.zeros((2, want[0].shape[1]), np.float16)
    old = Query(ep.instr_id, ep.instruction, ep.scan, ep.path[0], 3.0)
    with EmbeddingCache(path, state, obs, mode="r") as r:
        got = r.get(qs + [old])
        assert (r.hits, r.misses) == (len(qs) + 1, 0) and len(r) == len(qs) + 1
        assert all(torch.equal(a, b) for a, b in zip(got, want)) and torch.equal(
            got[-1], torch.ones(3, want[0].shape[1])
        )
    with EmbeddingCache(path, imagine, obs, mode="a") as w:  # the other brain: its own entries only
        assert len(w) == 0
        other = w.get(qs)
        assert (w.hits, w.misses) == (0, len(qs)) and not torch.equal(other[0], want[0])
    with EmbeddingCache(path, state, obs, mode="a") as w:  # the writer drops the incomplete part
        assert len(w) == len(qs) + 1
    with h5py.File(path, "r") as f:
        assert list(f[f"{state.digest}/@packed"]) == ["000000"] and list(f[f"{imagine.digest}/@packed"]) == ["000000"]
    with EmbeddingCache(path, state, obs, mode="r") as r:
        assert all(torch.equal(a, b) for a, b in zip(r.get(qs), want)) and r.misses == 0
        with pytest.raises(ConfigError, match="repack needs the writer"):
            r.repack()
    with EmbeddingCache(path, state, obs, mode="a") as w:  # repack: the per-key entry moves into a part
        assert w.repack(progress=False) == 1 and w.repack(progress=False) == 0
    with h5py.File(path, "r") as f:
        assert list(f[state.digest]) == ["@packed"] and list(f[f"{state.digest}/@packed"]) == ["000000", "000001"]
    with EmbeddingCache(path, state, obs, mode="r") as r:
        got = r.get(qs + [old])
        assert r.misses == 0 and len(r) == len(qs) + 1 and not r.legacy
        assert all(torch.equal(a, b) for a, b in zip(got, want)) and torch.equal(got[-1], torch.ones_like(got[-1]))


def _write_legacy_brain(new: Path, old: Path, step: int) -> None:
    """The brain directory ``new`` as the flat format before train/checkpoint.py wrote it, at ``step``."""
    from safetensors.torch import save_file

    from textdreamer.brains.trained import brain_digest
    from textdreamer.checkpoint import read_checkpoint

    old.mkdir()
    meta = json.loads((new / "state.json").read_text())
    ck = read_checkpoint(new / f"ckpt/step_{step:07d}", resumable=True)
    save_file(ck.weights, str(old / f"weights-{step}.safetensors"))
    save_file(ck.weights, str(old / "best.safetensors"))
    opt = ck.state["optimizer"]
    tensors = {f"state.{i}.{k}": v for i, st in opt["state"].items() for k, v in st.items()}
    tensors["rng.torch"] = torch.tensor(ck.state["rng"]["torch"], dtype=torch.uint8)
    save_file(tensors, str(old / f"optim-{step}.safetensors"), {"param_groups": json.dumps(opt["param_groups"])})
    last = ck.state["trainer"]["last"]
    digest = brain_digest(old / "best.safetensors", meta["lm_fingerprint"], meta["kind"])
    for k in ("checkpoint", "previous"):
        meta.pop(k)
    meta |= {
        "step": step,
        "last": last,
        "weights": f"weights-{step}.safetensors",
        "optimizer": f"optim-{step}.safetensors",
    }
    meta["best"] = {"step": step, **last, "file": "best.safetensors", "digest": digest}
    (old / "state.json").write_text(json.dumps(meta))


def test_damaged_brain_checkpoint_falls_back_and_the_old_format_still_resumes(setup, tmp_path, capsys):
    """The last checkpoint damaged: resume from the one before gives the uninterrupted run's weights;
    a directory of the old flat format loads and resumes; a damaged best or every checkpoint damaged is
    a one-line DataError."""
    import shutil

    from textdreamer.errors import DataError

    root, lm = setup
    cfg = _cfg("brain.steps=20")
    full = train_brain("state", root, "R2R", lm, cfg, tmp_path / "full", log=_quiet)
    assert sorted(p.name for p in (tmp_path / "full" / "ckpt").iterdir() if p.name.startswith("step_")) == [
        "step_0000010",
        "step_0000020",
    ]
    assert (full["checkpoint"], full["previous"]) == ("ckpt/step_0000020", "ckpt/step_0000010")
    want = load_file(str(tmp_path / "full" / "ckpt/step_0000020/model.safetensors"))

    def same_as_full(res: dict, out: Path) -> None:
        got = load_file(str(out / res["checkpoint"] / "model.safetensors"))
        assert res["step"] == 20 and got.keys() == want.keys()
        assert all(torch.allclose(got[k], want[k], atol=1e-6) for k in want)
        assert load_brain(out)[1]["best"]["val_loss"] == pytest.approx(full["best"]["val_loss"], abs=1e-5)

    cut = tmp_path / "cut"
    shutil.copytree(tmp_path / "full", cut)
    f = cut / "ckpt/step_0000020/optimizer.safetensors"
    f.write_bytes(f.read_bytes()[:100])
    capsys.readouterr()
    same_as_full(train_brain("state", root, "R2R", lm, cfg, cut, resume=True, log=_quiet), cut)
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("textdreamer")]  # no progress bars
    assert len(err) == 1 and "step_0000020/optimizer.safetensors: truncated or damaged safetensors file" in err[0]
    assert err[0].endswith("resuming from ckpt/step_0000010")

    legacy = tmp_path / "legacy"
    _write_legacy_brain(tmp_path / "full", legacy, 10)
    assert load_brain(legacy)[1]["best"]["file"] == "best.safetensors"
    res = train_brain("state", root, "R2R", lm, cfg, legacy, resume=True, log=_quiet)
    same_as_full(res, legacy)
    assert not list(legacy.glob("weights-*")) and not list(legacy.glob("optim-*"))

    best = cut / json.loads((cut / "state.json").read_text())["best"]["file"]
    best.write_bytes(best.read_bytes()[:-8])
    with pytest.raises(DataError, match="model.safetensors: truncated or damaged safetensors file"):
        load_brain(cut)
    for d in ("step_0000010", "step_0000020"):
        (cut / "ckpt" / d / "state.json").write_text("{")
    with pytest.raises(DataError, match="no intact checkpoint to resume from .*step_0000020/state.json: line 1"):
        train_brain("state", root, "R2R", lm, cfg, cut, resume=True, log=_quiet)
