"""The MiniLM-T5 backbone: the packaged pretrained MiniLM-L6 as the frozen encoder, a T5 decoder on top."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from textdreamer.brains.backbone import load_backbone
from textdreamer.brains.brain import make_brain
from textdreamer.brains.inputs import Observer, Sample
from textdreamer.brains.minilm_lm import build_minilm_t5, minilm_state_dict, minilm_tokenizer, save_minilm_t5
from textdreamer.brains.testing import save_tiny_t5
from textdreamer.config import load_config
from textdreamer.data.features import FeatureFile
from textdreamer.data.root import DatasetRoot
from textdreamer.errors import ConfigError
from textdreamer.train.lm_trainer import pretrain_lm
from tinyroot import make_tiny_root, write_random_features

DIM = 16
TINY_DECODER = {"num_decoder_layers": 1, "num_heads": 2, "d_kv": 16, "d_ff": 64}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def setup(tmp_path_factory, one_thread):
    """Tiny root with random view features and a MiniLM-T5 directory with a random (untrained) decoder."""
    base = tmp_path_factory.mktemp("minilm")
    root = DatasetRoot(make_tiny_root(base / "root"))
    write_random_features(root, DIM)
    return root, save_minilm_t5(base / "lm", **TINY_DECODER)


def _same_as_packaged(encoder) -> bool:
    sd = encoder.state_dict()
    ref = minilm_state_dict()
    return set(ref) <= set(sd) and all(torch.equal(sd[k], v) for k, v in ref.items())


def _batch(root, n=3):
    obs = Observer(root, FeatureFile(root.feature_file()))
    ep = root.episodes("R2R", "train")[0]
    return obs.batch(
        [Sample(ep.instruction, ep.scan, vp, 0.3 * i, "left: a kitchen") for i, vp in enumerate(ep.path[:n])]
    )


def test_loads_through_load_backbone_frozen_with_minilm_weights(setup, tmp_path):
    _, lm = setup
    assert json.loads((lm / "config.json").read_text())["model_type"] == "minilm_t5"
    bb = load_backbone(lm)
    assert bb.kind == "minilm_t5" and bb.d_model == 384 and bb.qformer_init is None
    assert not bb.lm.training and not any(p.requires_grad for p in bb.lm.parameters())
    assert _same_as_packaged(bb.lm.get_encoder())
    tok = bb.tokenizer  # MiniLM's WordPiece: uncased, [SEP] ends a sequence, [PAD] pads
    assert tok.tokenize("Walk past the Kitchen") == ["walk", "past", "the", "kitchen"]
    assert (tok.eos_token, tok.pad_token_id, len(tok)) == ("[SEP]", 0, 30522)
    ids = tok("done: nothing yet; now: walk", add_special_tokens=False)["input_ids"]
    assert bb.lm.tidy_text(tok.decode(ids)) == "done: nothing yet; now: walk"
    # the span-corruption sentinels a generation starts with are not label text (T5's are dropped too)
    assert bb.lm.tidy_text("[unused0] a kitchen [unused12] ; now : walk") == "a kitchen; now: walk"
    assert bb.fingerprint != load_backbone(save_tiny_t5(tmp_path / "t5")).fingerprint


def test_brain_trains_with_minilm_frozen(setup):
    root, lm = setup
    cfg = load_config("tiny").brain
    brain = make_brain("state", load_backbone(lm), cfg, DIM)
    before = {k: v.clone() for k, v in brain.lm.state_dict().items()}
    brain.train()
    assert not brain.lm.training and not brain.lm.get_encoder().training
    opt = torch.optim.AdamW([p for p in brain.parameters() if p.requires_grad], lr=1e-3)
    inp = _batch(root)
    for _ in range(3):
        loss = brain(inp)
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        grads = [p.grad for p in brain.qformer.parameters() if p.grad is not None]
        assert grads and any(g.abs().sum() > 0 for g in grads)
        assert all(p.grad is None for p in brain.lm.parameters())
        opt.step()
    after = brain.lm.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # the whole LM, MiniLM included
    assert _same_as_packaged(brain.lm.get_encoder())
    brain.eval()
    hidden, mask = brain.encode(inp)
    m = brain.num_queries + brain._prompt_ids(inp)[0].shape[1]
    assert hidden.shape == (3, m, 384) and mask.shape == (3, m) and torch.isfinite(hidden).all()
    with pytest.raises(ConfigError, match="512 positions"):
        make_brain("state", load_backbone(lm), load_config("tiny", ["brain.max_prompt_tokens=510"]).brain, DIM)
    texts = brain.generate(inp, max_new_tokens=4)
    assert len(texts) == 3 and all(isinstance(t, str) for t in texts)
    # the decoder's key/value cache gives the same tokens as recomputing everything
    embeds, amask = brain.lm_inputs(inp)
    kw = {"inputs_embeds": embeds, "attention_mask": amask, "do_sample": False, "max_new_tokens": 4}
    with torch.no_grad():
        assert torch.equal(brain.lm.generate(**kw), brain.lm.generate(**kw, use_cache=False))


def test_pretrain_option_trains_only_the_decoder(setup, tmp_path):
    root, _ = setup
    ov = ["lm.encoder=minilm", "lm.steps=3", "lm.dropout=0.0", "lm.num_decoder_layers=1", "lm.corpus_labels=false"]
    cfg = load_config("tiny", ov).lm
    m = pretrain_lm(root, "R2R", cfg, tmp_path / "lm", log=lambda *_: None)
    assert m["encoder"] == "minilm" and np.isfinite(m["heldout_loss"])
    assert 0 < m["trained_parameters"] < m["parameters"] - 22_000_000  # the 22.7M MiniLM is not trained
    bb = load_backbone(tmp_path / "lm")
    assert bb.kind == "minilm_t5" and _same_as_packaged(bb.lm.get_encoder())
    fresh = build_minilm_t5(minilm_tokenizer(), 1, cfg.num_heads, cfg.d_kv, cfg.d_ff, 0.0, cfg.seed)
    assert not torch.equal(fresh.lm_head.weight, bb.lm.lm_head.weight)  # the decoder did learn
    with pytest.raises(ConfigError, match="lm.encoder"):
        pretrain_lm(root, "R2R", load_config("tiny", ["lm.encoder=bert"]).lm, tmp_path / "x", log=lambda *_: None)
