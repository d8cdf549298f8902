"""LM backbone: both checkpoint kinds load through one loader; the embedded LM pretrains on train text only."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from textdreamer.brains.backbone import load_backbone
from textdreamer.brains.pretrain import noise_mask, span_corrupt, train_corpus
from textdreamer.brains.testing import save_tiny_instructblip, save_tiny_t5
from textdreamer.brains.tokenizer import sentinel, sentinel_ids, train_tokenizer
from textdreamer.cli import main
from textdreamer.config import load_config
from textdreamer.data.root import DatasetRoot
from textdreamer.errors import ConfigError, DataError
from textdreamer.train.lm_trainer import pretrain_lm


def _frozen(lm) -> bool:
    return not lm.training and not any(p.requires_grad for p in lm.parameters())


def test_tokenizer_t5_layout(tmp_path):
    tok = train_tokenizer(
        ["walk past the red sofa", "turn left at the kitchen table"] * 10, vocab_size=120, extra_ids=8
    )
    assert (tok.pad_token_id, tok.eos_token_id, tok.unk_token_id) == (0, 1, 2)
    ids = sentinel_ids(tok, 8)
    assert ids[0] == len(tok) - 1 and ids == sorted(ids, reverse=True)  # <extra_id_0> is the top id
    assert tok("Walk")["input_ids"][-1] == tok.eos_token_id
    tok.save_pretrained(str(tmp_path))
    from transformers import AutoTokenizer

    back = AutoTokenizer.from_pretrained(str(tmp_path))
    assert back("Walk PAST the sofa")["input_ids"] == tok("walk past the sofa")["input_ids"]  # lower-cased
    assert back.convert_tokens_to_ids(sentinel(3)) == ids[3]
    # the labels' punctuation is in the vocabulary though the training text has none
    text = "done: walk past the sofa; now: turn left"
    assert tok.unk_token_id not in tok(text)["input_ids"] and back(text)["input_ids"] == tok(text)["input_ids"]
    assert back.decode(back(text)["input_ids"], skip_special_tokens=True) == text


def test_tokenizer_keeps_the_corpus_words_whole():
    """BPE merges a small corpus's frequent words into one piece each (the Unigram trainer, asked for 4,000
    pieces, kept ~450 on SYN's labels and spelled "with" as "▁wi t h"), the same way in every process."""
    texts = ["left: a kitchen with a large wooden table; behind: a hallway with a small plant"] * 50
    tok = train_tokenizer(texts, vocab_size=4000, extra_ids=8)
    assert tok.tokenize("a kitchen with a large wooden table") == [
        "▁a", "▁kitchen", "▁with", "▁a", "▁large", "▁wooden", "▁table"
    ]  # fmt: skip
    assert tok.get_vocab() == train_tokenizer(list(texts), vocab_size=4000, extra_ids=8).get_vocab()


def test_span_corruption_roundtrip():
    rng = np.random.default_rng(0)
    ids = np.arange(100, 160)
    mask = noise_mask(len(ids), 0.15, 3.0, rng)
    assert mask.sum() == 9 and not mask.all()
    sent = [1000 + k for k in range(10)]
    inp, tgt = span_corrupt(ids, mask, sent, eos=1)
    # Reconstruct: replace each sentinel in the input by its span from the target.
    spans, cur = {}, None
    for t in tgt[:-1]:
        if t in sent:
            cur = t
            spans[cur] = []
        else:
            spans[cur].append(t)
    rebuilt = [x for t in inp[:-1] for x in (spans[t] if t in sent else [t])]
    assert rebuilt == ids.tolist() and inp[-1] == tgt[-1] == 1


@pytest.mark.parametrize("kind", ["t5", "instructblip"])
def test_both_checkpoint_kinds_load(tmp_path, kind):
    d = (save_tiny_t5 if kind == "t5" else save_tiny_instructblip)(tmp_path / kind)
    bb = load_backbone(d)
    assert bb.kind == kind and _frozen(bb.lm)
    assert bb.lm.config.d_model == 32 and len(bb.tokenizer) == bb.lm.config.vocab_size
    if kind == "t5":
        assert bb.qformer_init is None
    else:
        from safetensors import safe_open

        with safe_open(str(d / "model.safetensors"), "pt") as f:
            saved_q = f.get_tensor("query_tokens")
            saved_lm = f.get_tensor("language_model.encoder.block.0.layer.0.SelfAttention.q.weight")
        init = bb.qformer_init
        assert torch.equal(init.query_tokens, saved_q) and init.query_tokens.shape == (1, 4, 32)
        assert torch.equal(bb.lm.encoder.block[0].layer[0].SelfAttention.q.weight, saved_lm)
        assert "language_projection" not in "".join(init.qformer) and set(init.language_projection) == {
            "weight",
            "bias",
        }
        assert init.config.encoder_hidden_size == 24  # the checkpoint's vision width
    # The frozen LM still generates.
    ids = bb.tokenizer(["walk past the kitchen"], return_tensors="pt")
    assert bb.lm.generate(**ids, max_new_tokens=3).shape[0] == 1


def test_loader_errors(tmp_path):
    with pytest.raises(DataError, match="config.json"):
        load_backbone(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "vit"}))  # not a language model
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(DataError, match="model_type.*got 'vit'"):
        load_backbone(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "gpt2"}))  # a causal LM, its weights damaged
    with pytest.raises(DataError, match="model.safetensors: truncated or damaged"):
        load_backbone(tmp_path)


def test_corpus_is_train_text_only(tiny_root):
    root = DatasetRoot(tiny_root)
    texts, info = train_corpus(root, "R2R")
    other = {e.instruction for s in ("val_seen", "val_unseen", "test") for e in root.episodes("R2R", s)}
    train = {e.instruction for e in root.episodes("R2R", "train")}
    assert train <= set(texts) and not other & set(texts)
    assert info["scans"] == sorted({e.scan for e in root.episodes("R2R", "train")})


def test_corpus_labels_add_the_prompts_and_the_train_labels_only(tiny_root):
    """lm.corpus_labels: the brains' prompts and the train split's label targets join the corpus (the
    answer template words reach the tokenizer as pieces); val labels never do; missing labels: one error."""
    from textdreamer.brains.brain import StateEstimationBrain
    from textdreamer.brains.labels import collect_labels, labels_path, read_labels
    from textdreamer.brains.pretrain import prompt_texts

    root = DatasetRoot(tiny_root)
    with pytest.raises(DataError, match=r"state_train\.jsonl.*labels collect"):
        train_corpus(root, "R2R", with_labels=True)
    for kind in ("state", "imagination"):
        collect_labels(root, "R2R", kind, ["train", "val_unseen"])
    plain, _ = train_corpus(root, "R2R")
    texts, info = train_corpus(root, "R2R", with_labels=True)
    targets = {k: {r["target"] for r in read_labels(labels_path(root, k, "train"))} for k in ("state", "imagination")}
    val = {r["target"] for k in targets for r in read_labels(labels_path(root, k, "val_unseen"))}
    assert targets["state"] and targets["imagination"] and set(plain) < set(texts)
    assert set(texts) - set(plain) == (targets["state"] | targets["imagination"] | set(prompt_texts())) - set(plain)
    assert any(StateEstimationBrain.task_prompt in t for t in texts)
    assert not (val - targets["state"] - targets["imagination"] - set(plain)) & set(texts)
    assert info["prompts"] == 2 and info["label_texts"] == sum(
        len(read_labels(labels_path(root, k, "train"))) for k in targets
    )
    answer = "done: nothing yet; now: walk"  # template words: fewer pieces, not letter by letter
    pieces = [len(train_tokenizer(t, vocab_size=400, extra_ids=8).tokenize(answer)) for t in (plain, texts)]
    assert pieces[1] < pieces[0]


def test_corpus_excludes_unseen_scan_captions(tiny_root):
    # Make scanB a val-only scan: its captions must not enter the corpus.
    ann = tiny_root / "annotations" / "R2R_train.json"
    recs = [r for r in json.loads(ann.read_text()) if r["scan"] == "scanA"]
    ann.write_text(json.dumps(recs))
    texts, info = train_corpus(DatasetRoot(tiny_root), "R2R")
    assert info["scans"] == ["scanA"]
    assert not any("sofa" in t or "office" in t or "railing" in t for t in texts)
    assert any("kitchen" in t for t in texts)


def test_pretrain_saves_a_loadable_checkpoint(tiny_root, tmp_path):
    out = tmp_path / "lm"
    for brain in ("state", "imagination"):  # the corpus holds the train labels' texts (lm.corpus_labels)
        assert main(["labels", "collect", "--root", str(tiny_root), "--dataset", "R2R", "--brain", brain]) == 0
    rc = main(
        [
            "lm",
            "pretrain",
            "--root",
            str(tiny_root),
            "--dataset",
            "R2R",
            "--config",
            "tiny",
            "--out",
            str(out),
            "lm.steps=20",
        ]
    )
    assert rc == 0
    m = json.loads((out / "pretrain_metrics.json").read_text())
    assert m["steps"] == 20 and np.isfinite(m["heldout_loss"]) and np.isfinite(m["unigram_baseline"])
    log = [json.loads(line) for line in (out / "pretrain_log.jsonl").read_text().splitlines()]
    assert len(log) == 20 and "heldout_loss" in log[-1]
    bb = load_backbone(out)
    assert bb.kind == "t5" and _frozen(bb.lm) and bb.lm.config.d_model == 32
    assert bb.tokenizer.convert_tokens_to_ids("<extra_id_0>") == len(bb.tokenizer) - 1


def test_pretrain_is_seeded(tiny_root, tmp_path):
    root = DatasetRoot(tiny_root)
    cfg = load_config("tiny", ["lm.steps=5", "lm.eval_every=5", "lm.corpus_labels=false"]).lm
    a = pretrain_lm(root, "R2R", cfg, tmp_path / "a", log=lambda *_: None)
    b = pretrain_lm(root, "R2R", cfg, tmp_path / "b", log=lambda *_: None)
    assert a["heldout_loss"] == b["heldout_loss"] and a["unigram_baseline"] == b["unigram_baseline"]


def test_full_target_fraction_reconstructs_the_whole_text():
    from textdreamer.brains.pretrain import corrupt_batch

    cfg = load_config("tiny").lm
    chunks = [np.arange(10, 30), np.arange(40, 52)]
    cfg.full_target_len = 16
    rng = np.random.default_rng(0)
    sent, eos, pad = [99, 98, 97, 96, 95, 94], 1, 0
    full = corrupt_batch(chunks, cfg, sent, eos, pad, rng, full_target_frac=1.0)
    for b, c in enumerate(chunks):
        y = full["labels"][b][full["labels"][b] != -100].tolist()
        assert y == c[:16].tolist() + [eos]  # the chunk (first full_target_len tokens), no sentinels
        x = [t for t in full["input_ids"][b].tolist() if t != pad]
        assert not any(t in sent for t in x) and len(x) < len(y) and set(x) <= set(y)  # tokens deleted, no sentinels
    spans = corrupt_batch(chunks, cfg, sent, eos, pad, np.random.default_rng(0))
    assert all(spans["labels"][b][0].item() == sent[0] for b in range(2))  # span targets start with a sentinel


def test_pretrain_resume_equals_uninterrupted(tiny_root, tmp_path, monkeypatch, capsys):
    """Stopped after its step-4 checkpoint, ``lm pretrain --resume`` reaches the uninterrupted run's
    weights and metrics; a truncated last checkpoint falls back to the previous one."""
    from safetensors.torch import load_file

    from textdreamer.train.loop import TrainLoop

    root = DatasetRoot(tiny_root)
    ov = ["lm.steps=10", "lm.eval_every=4", "lm.corpus_labels=false"]
    full = pretrain_lm(root, "R2R", load_config("tiny", ov).lm, tmp_path / "full", log=lambda *_: None)
    want = load_file(str(tmp_path / "full" / "model.safetensors"))
    orig = TrainLoop.save

    def stop_at_4(self, *a, **k):
        orig(self, *a, **k)
        if self.step == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(TrainLoop, "save", stop_at_4)
    with pytest.raises(KeyboardInterrupt):
        pretrain_lm(root, "R2R", load_config("tiny", ov).lm, tmp_path / "cut", log=lambda *_: None)
    monkeypatch.setattr(TrainLoop, "save", orig)
    argv = ["lm", "pretrain", "--root", str(tiny_root), "--dataset", "R2R", "--config", "tiny", *ov, "--resume"]
    assert main([*argv, "--out", str(tmp_path / "cut")]) == 0
    got = load_file(str(tmp_path / "cut" / "model.safetensors"))
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    m = json.loads((tmp_path / "cut" / "pretrain_metrics.json").read_text())
    assert (m["heldout_loss"], m["unigram_baseline"]) == (full["heldout_loss"], full["unigram_baseline"])
    log = [json.loads(line) for line in (tmp_path / "cut" / "pretrain_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, 11))

    f = tmp_path / "full" / "ckpt" / "step_0000010" / "optimizer.safetensors"
    f.write_bytes(f.read_bytes()[:50])  # the last checkpoint damaged: resume from step 8, train 2 steps again
    capsys.readouterr()
    assert main([*argv, "--out", str(tmp_path / "full")]) == 0
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("textdreamer")]
    assert len(err) == 1 and err[0].endswith("resuming from ckpt/step_0000008")
    again = load_file(str(tmp_path / "full" / "model.safetensors"))
    assert all(torch.equal(again[k], want[k]) for k in want)
    with pytest.raises(ConfigError, match="meta.json: --resume with another lm"):
        pretrain_lm(root, "R2R", load_config("tiny", [*ov, "lm.lr=0.01"]).lm, tmp_path / "full", resume=True)
