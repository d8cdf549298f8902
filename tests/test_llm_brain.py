"""Decoder-only brains (a frozen causal LM behind the Q-Former), the GGUF -> safetensors conversion of the
packaged LLMs, their lookup through distribution metadata, and the one-line error when one is absent."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import gguf
import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from transformers import (
    AutoModelForCausalLM,
    InstructBlipConfig,
    InstructBlipForConditionalGeneration,
    InstructBlipQFormerConfig,
    InstructBlipVisionConfig,
    LlamaConfig,
    LlamaForCausalLM,
)
from transformers.convert_slow_tokenizer import bytes_to_unicode

from textdreamer.brains import llm_sources
from textdreamer.brains.backbone import lm_states, load_backbone
from textdreamer.brains.brain import BrainInput, make_brain
from textdreamer.brains.cache import EmbeddingCache, Query
from textdreamer.brains.directions import candidates, snap_heading
from textdreamer.brains.inputs import Observer, Sample
from textdreamer.brains.testing import save_tiny_llama
from textdreamer.brains.trained import load_brain
from textdreamer.cli import main
from textdreamer.config import load_config
from textdreamer.data.features import FeatureFile
from textdreamer.data.root import DatasetRoot
from textdreamer.data.views import ViewText
from textdreamer.errors import ConfigError, DataError
from textdreamer.viz.figures import prompt_token_groups
from tinyroot import labelled_tiny_root

DIM = 16
TRAINABLE = ("query_tokens", "qformer.", "language_projection.", "view_proj.", "view_norm.")


def _quiet(*_):
    pass


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def setup(tmp_path_factory, one_thread):
    """Tiny root with random view features and both label kinds, and a tiny random LLaMA directory."""
    base = tmp_path_factory.mktemp("llm_brain")
    return labelled_tiny_root(base / "root", DIM), save_tiny_llama(base / "llama")


def _cfg(*ov):
    # a prompt budget over the prompts' length: rows differ in length, so padding is exercised
    return load_config("tiny", ["brain.max_prompt_tokens=400", *ov]).brain


def _brain(lm: Path, kind: str = "imagination", *ov):
    """A brain on the tiny LLaMA, its LM re-drawn with std 0.5 (the default 0.02 of 2 layers of width 32 gives
    near-uniform logits: vanishing gradients and empty greedy texts)."""
    backbone = load_backbone(lm)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in backbone.lm.parameters():
            if p.dim() > 1:
                p.copy_(torch.randn(p.shape, generator=gen) * 0.5)
    return make_brain(kind, backbone, _cfg(*ov), DIM)


def _batch(root: DatasetRoot) -> tuple[Observer, BrainInput]:
    """Three samples of different instructions (so prompts of different lengths) with targets."""
    obs = Observer(root, FeatureFile(root.feature_file()))
    eps = root.episodes("R2R", "train")
    targets = ["left: a kitchen", "ahead: a hallway with a red rug; left: a bedroom", "right: stairs"]
    samples = [Sample(ep.instruction, ep.scan, ep.path[i], 0.3 * i, t) for i, (ep, t) in enumerate(zip(eps, targets))]
    return obs, obs.batch(samples)


def _row(inp: BrainInput, b: int) -> BrainInput:
    return BrainInput(
        inp.instructions[b : b + 1],
        inp.views[b : b + 1],
        inp.angles[b : b + 1],
        None if inp.candidates is None else inp.candidates[b : b + 1],
        None if inp.targets is None else inp.targets[b : b + 1],
        None if inp.view_dirs is None else inp.view_dirs[b : b + 1],
        None if inp.candidate_captions is None else inp.candidate_captions[b : b + 1],
    )


# ---- the decoder-only brain -------------------------------------------------------------------------


def test_causal_backbone_loads_frozen(setup):
    _, lm = setup
    bb = load_backbone(lm)
    assert isinstance(bb.lm, LlamaForCausalLM) and bb.kind == "llama" and bb.decoder_only and bb.d_model == 32
    assert not bb.lm.training and all(not p.requires_grad for p in bb.lm.parameters())
    assert bb.tokenizer.pad_token_id is not None and bb.tokenizer.bos_token_id is not None


def test_instructblip_vicuna_loads_its_causal_lm_and_qformer(setup, tmp_path):
    """An InstructBLIP checkpoint with a causal ``text_config`` (InstructBLIP-Vicuna's layout, tied
    embeddings: no lm_head in the file) through the same loader."""
    root, lm = setup
    tok = load_backbone(lm).tokenizer
    text = LlamaConfig(
        vocab_size=len(tok),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=1,
        num_attention_heads=2,
        num_key_value_heads=1,
        tie_word_embeddings=True,
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
    )
    vision = InstructBlipVisionConfig(
        hidden_size=24, intermediate_size=48, num_hidden_layers=1, num_attention_heads=2, image_size=28, patch_size=14
    )
    qformer = InstructBlipQFormerConfig(
        vocab_size=len(tok),
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        max_position_embeddings=64,
        pad_token_id=tok.pad_token_id,
    )
    cfg = InstructBlipConfig(
        vision_config=vision.to_dict(), qformer_config=qformer.to_dict(), text_config=text.to_dict(), num_query_tokens=4
    )
    torch.manual_seed(0)
    ib = InstructBlipForConditionalGeneration(cfg)
    ib.save_pretrained(str(tmp_path / "ibv"))
    tok.save_pretrained(str(tmp_path / "ibv"))
    bb = load_backbone(tmp_path / "ibv")
    assert bb.kind == "instructblip" and isinstance(bb.lm, LlamaForCausalLM) and bb.decoder_only
    ref = ib.language_model.state_dict()
    assert set(bb.lm.state_dict()) == set(ref) and all(torch.equal(v, ref[k]) for k, v in bb.lm.state_dict().items())
    brain = make_brain("state", bb, _cfg(), DIM)
    assert torch.equal(brain.query_tokens.detach(), ib.query_tokens.detach())
    assert torch.equal(brain.language_projection.weight.detach(), ib.language_projection.weight.detach())
    loss = brain(_batch(root)[1])
    loss.backward()
    assert torch.isfinite(loss) and brain.query_tokens.grad is not None


def test_states_shapes_prefix_mask_and_rows_alone(setup):
    root, lm = setup
    brain = _brain(lm).eval()
    _, inp = _batch(root)
    assert brain.decoder_only and brain._bos == [brain.tokenizer.bos_token_id]
    with torch.no_grad():
        hidden, mask = brain.encode(inp)
        p_ids, p_mask = brain._prompt_ids(inp)
        n = brain.num_queries
        assert hidden.shape == (3, n + p_ids.shape[1], 32) and mask.shape == hidden.shape[:2]
        assert (mask[:, :n] == 1).all() and torch.equal(mask[:, n:], p_mask)
        lengths = mask.sum(1)
        assert len(set(lengths.tolist())) == 3  # rows of different lengths: right padding
        assert torch.equal(mask, (torch.arange(mask.shape[1])[None] < lengths[:, None]).long())  # a prefix
        # E_t: the LM's last hidden states (after its final norm) over queries + prompt, <bos> left out
        embeds, full = brain.lm_inputs(inp)
        out = brain.lm(inputs_embeds=embeds, attention_mask=full, output_hidden_states=True)
        assert torch.allclose(hidden, out.hidden_states[-1][:, 1:], atol=1e-5)
        for b in range(3):  # a row's states do not depend on its batch
            alone, alone_mask = brain.encode(_row(inp, b))
            k = int(lengths[b])
            assert alone.shape[1] == k and alone_mask.sum() == k
            assert torch.allclose(alone[0], hidden[b, :k], atol=1e-5)


def _hf_target_losses(brain, inp: BrainInput) -> list[float]:
    """Each row's summed target cross-entropy by HF's own loss over the brain's [prompt; target] sequence."""
    tok = brain.tokenizer
    embeds, mask = brain.lm_inputs(inp)
    rows = []
    for b, target in enumerate(inp.targets):
        ids = tok(target, add_special_tokens=False)["input_ids"] + [tok.eos_token_id]
        k = int(mask[b].sum())
        seq = torch.cat([embeds[b, :k], brain.lm.get_input_embeddings()(torch.tensor(ids))])[None]
        labels = torch.tensor([[-100] * k + ids])
        rows.append(float(brain.lm(inputs_embeds=seq, labels=labels).loss) * len(ids))  # HF's shift and CE
    return rows


def test_query_norm_puts_each_query_at_the_lms_token_norm(setup):
    """brain.query_norm: every projected query row has the frozen LM's mean token-embedding norm, its direction
    is W_p's, and nothing new is saved."""
    root, lm = setup
    plain, normed = _brain(lm).eval(), _brain(lm, "imagination", "brain.query_norm=true").eval()
    normed.load_trainable_state_dict(plain.trainable_state_dict())  # the same trained weights
    assert normed.trainable_state_dict().keys() == plain.trainable_state_dict().keys()
    _, inp = _batch(root)
    with torch.no_grad():
        q, q0 = normed.queries(inp), plain.queries(inp)
    token_norm = normed.lm.get_input_embeddings().weight.norm(dim=-1).mean()
    assert torch.allclose(q.norm(dim=-1), token_norm.expand(q.shape[:2]), rtol=1e-5)
    assert torch.allclose(torch.nn.functional.cosine_similarity(q, q0, dim=-1), torch.ones(q.shape[:2]), atol=1e-5)


def test_soft_words_are_mixtures_of_the_lms_token_embeddings(setup):
    """brain.soft_words=k: the last k query rows are softmax(W_p Q' E^T) E over the frozen input embedding table (a
    row made one-hot is exactly a token's embedding), the others stay W_p Q'; gradients reach W_p and not E, and
    nothing new is saved."""
    root, lm = setup
    plain, soft = _brain(lm).eval(), _brain(lm, "imagination", "brain.soft_words=2").eval()
    soft.load_trainable_state_dict(plain.trainable_state_dict())
    assert soft.trainable_state_dict().keys() == plain.trainable_state_dict().keys()
    _, inp = _batch(root)
    table = soft.lm.get_input_embeddings().weight
    q = soft.queries(inp)
    with torch.no_grad():
        free = plain.queries(inp)
        expected = torch.cat([free[:, :-2], torch.softmax(free[:, -2:] @ table.T, -1) @ table], 1)
    assert q.shape == free.shape and plain.num_queries == 4 and torch.allclose(q, expected, atol=1e-5)
    assert not torch.allclose(q[:, -2:], free[:, -2:])
    one_hot = soft.soft_words(table[3:4] * 1e3)[0]  # a row far along token 3's embedding: the softmax is one-hot
    assert torch.allclose(one_hot, table[3], atol=1e-4)
    table_before = table.detach().clone()
    q.pow(2).sum().backward()
    assert soft.language_projection.weight.grad is not None and soft.language_projection.weight.grad.abs().sum() > 0
    assert table.grad is None and torch.equal(table, table_before)


def test_loss_is_the_lms_own_loss_on_the_targets(setup):
    """The brain's loss and each row's summed target cross-entropy (``target_nll``, what ``brain eval --rank``
    ranks by) equal HF's own loss over [prompt; target] row by row; with prompt_first too."""
    root, lm = setup
    brain = _brain(lm).eval()
    _, inp = _batch(root)
    n_tokens = sum(len(brain.tokenizer(t, add_special_tokens=False)["input_ids"]) + 1 for t in inp.targets)
    with torch.no_grad():
        loss, correct, total = brain.loss_and_accuracy(inp)
        rows = _hf_target_losses(brain, inp)
        assert brain.target_nll(inp).tolist() == pytest.approx(rows, rel=1e-5)
        first = _brain(lm, "imagination", "brain.prompt_first=true").eval()
        assert first.target_nll(inp).tolist() == pytest.approx(_hf_target_losses(first, inp), rel=1e-4)
    assert total == n_tokens and 0 <= correct <= total
    assert float(loss) == pytest.approx(sum(rows) / n_tokens, rel=1e-5, abs=1e-5)


def test_training_moves_the_qformer_not_the_lm(setup):
    root, lm = setup
    brain = _brain(lm)
    _, inp = _batch(root)
    names = {n for n, p in brain.named_parameters() if p.requires_grad}
    assert names and all(n.startswith(TRAINABLE) for n in names)
    lm_before = {k: v.clone() for k, v in brain.lm.state_dict().items()}
    q_before = {k: v.clone() for k, v in brain.trainable_state_dict().items()}
    opt = torch.optim.AdamW([p for p in brain.parameters() if p.requires_grad], lr=1e-2)
    brain.train()
    assert not brain.lm.training
    losses = []
    for _ in range(25):  # (9.4 -> 6.7)
        loss = brain(inp)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0] and max(losses[-5:]) < min(losses[:5])
    assert all(torch.equal(v, lm_before[k]) for k, v in brain.lm.state_dict().items())
    after = brain.trainable_state_dict()
    assert not torch.equal(after["query_tokens"], q_before["query_tokens"])
    moved = [k for k in after if k.startswith("qformer.") and not torch.equal(after[k], q_before[k])]
    assert len(moved) > len([k for k in after if k.startswith("qformer.")]) // 2


def test_generate_batched_equals_one_by_one(setup):
    root, lm = setup
    brain = _brain(lm).eval()
    _, inp = _batch(root)
    assert len(set(brain.encode(inp)[1].sum(1).tolist())) == 3  # left padding is needed
    texts = brain.generate(inp, max_new_tokens=6)
    assert len(texts) == 3 and any(texts)
    assert [brain.generate(_row(inp, b), max_new_tokens=6)[0] for b in range(3)] == texts


def test_prompt_first_reuses_the_prefix_and_equals_one_sequence(setup):
    """``brain.prompt_first``: [<bos>; system + instruction] runs once per distinct instruction, without
    gradient, as a KV cache; the loss, E_t (rows: queries, prefix, rest) and texts equal those of the
    same sequence in one forward, and gradients still reach the queries."""
    root, lm = setup
    brain = _brain(lm, "imagination", "brain.prompt_first=true").eval()
    obs, inp = _batch(root)
    inp = obs.batch([*[Sample(inp.instructions[0], s.scan, s.viewpoint, s.heading) for s in _samples(root)], *[]])
    inp.targets = ["left: a kitchen", "ahead: a hall", "right: stairs with a rug"][: len(inp)]
    calls = []
    hook = brain.lm.base_model.register_forward_pre_hook(
        lambda m, a, kw: calls.append(kw["attention_mask"].shape[0]), with_kwargs=True
    )
    with torch.no_grad():
        loss, _, total = brain.loss_and_accuracy(inp)
        hidden, mask = brain.encode(inp)
    hook.remove()
    assert calls == [1, len(inp), 1, len(inp)]  # one instruction: one prefix row for the whole batch
    embeds, full_mask = brain.lm_inputs(inp)  # the same sequence in one piece
    with torch.no_grad():
        logits, gold, _ = brain._causal_logits(
            *brain._causal_states(embeds, full_mask, brain._target_rows(inp.targets))
        )
        want = torch.nn.functional.cross_entropy(logits, gold)
        full = lm_states(brain.lm, full_mask, inputs_embeds=embeds)
    assert total == len(gold) and float(loss) == pytest.approx(float(want), rel=1e-5)
    nq = brain.num_queries
    for k in range(len(inp)):
        rows = full[k, 1 : int(full_mask[k].sum())]  # <bos> left out: prefix, queries, rest
        p = len(brain._split_rows(inp)[k][0])
        expect = torch.cat([rows[p : p + nq], rows[:p], rows[p + nq :]])
        assert int(mask[k].sum()) == len(expect) and torch.allclose(hidden[k, : len(expect)], expect, atol=1e-4)
    texts = brain.generate(inp, max_new_tokens=5)
    assert [brain.generate(_row(inp, b), max_new_tokens=5)[0] for b in range(len(inp))] == texts
    brain.train()
    brain(inp).backward()
    assert brain.query_tokens.grad is not None and float(brain.query_tokens.grad.norm()) > 0


def test_view_captions_put_each_candidates_caption_in_the_prompt(setup, tmp_path):
    """``brain.view_captions``: the Observer gives each candidate the caption of the view toward it; the
    imagination prompt lists "left (caption)", the state prompt "Around: ..."; the blind twin's prompt is the
    plain one; a batch without captions is one ValueError line, a root without its captions file a DataError."""
    root, lm = setup
    obs = Observer(root, FeatureFile(root.feature_file()), view_captions=True)
    samples = _samples(root)
    inp = obs.batch(samples)
    text = ViewText(root)
    for s, words, caps in zip(samples, inp.candidates, inp.candidate_captions, strict=True):
        g = root.graph(s.scan)
        cands = candidates(g, s.viewpoint, snap_heading(s.heading))
        assert [w for _, w in cands] == words and len(caps) == len(words) > 0
        want = [text.global_caption(s.scan, s.viewpoint, g.candidate_view(s.viewpoint, nb)) for nb, _ in cands]
        assert caps == [" ".join(c.lower().split()).rstrip(".") for c in want]
    inp.targets = ["left: a kitchen", "ahead: a hall", "right: stairs with a rug"]
    imagination = _brain(lm, "imagination", "brain.view_captions=true").eval()
    items = imagination.prompt_candidates(inp)
    assert items == [[f"{w} ({c})" for w, c in zip(ws, cs)] for ws, cs in zip(inp.candidates, inp.candidate_captions)]

    def prompt(brain):  # (the tiny tokenizer lower-cases and has no brackets: <unk>, skipped)
        return brain.tokenizer.decode(brain._prompt_ids(inp)[0][0], skip_special_tokens=True)

    listed = ", ".join(items[0]).replace("(", "").replace(")", "")
    assert f"candidates: {listed}." in prompt(imagination)
    state = _brain(lm, "state", "brain.view_captions=true").eval()
    assert f"around: {listed}. answer as: done:" in prompt(state)
    plain, blind = (
        _brain(lm, "imagination").eval(),
        _brain(lm, "imagination", "brain.view_captions=true", "brain.zero_visual=true"),
    )
    assert blind.prompt_candidates(inp) == inp.candidates
    assert torch.equal(blind._prompt_ids(inp)[0], plain._prompt_ids(inp)[0])
    with torch.no_grad():
        assert torch.isfinite(imagination(inp))
        seen, plain_rows = imagination.encode(inp)[1].sum(1), plain.encode(inp)[1].sum(1)
    assert bool((seen > plain_rows).all())  # the captions are prompt tokens the states cover
    groups, _, _ = prompt_token_groups(imagination, obs, samples[0])
    assert items[0] == [g for g in groups if g in items[0]]  # each captioned candidate is one group of the figure
    with pytest.raises(ValueError, match="brain.view_captions needs BrainInput.candidate_captions"):
        imagination.prompt_candidates(Observer(root, FeatureFile(root.feature_file())).batch(samples))
    bare = DatasetRoot(shutil.copytree(root.path, tmp_path / "bare"), work=tmp_path / "bare_work")
    shutil.rmtree(bare.captions_file(samples[0].scan).parent)
    with pytest.raises(DataError, match="captions file not found"):
        Observer(bare, FeatureFile(root.feature_file()), view_captions=True).batch(samples)


def _samples(root: DatasetRoot) -> list[Sample]:
    ep = root.episodes("R2R", "train")[0]
    return [Sample(ep.instruction, ep.scan, vp, 0.5 * i) for i, vp in enumerate(ep.path[:3])]


def test_brain_train_cli_on_a_causal_lm_then_cache(setup, tmp_path):
    root, lm = setup
    before = load_file(str(lm / "model.safetensors"))
    out = tmp_path / "brain"
    args = ["--root", str(root.path), "--dataset", "R2R", "--lm", str(lm), "--config", "tiny", "--out", str(out)]
    assert main(["brain", "train", "--brain", "state", *args, "brain.steps=4", "brain.eval_every=2"]) == 0
    brain, meta = load_brain(out)
    assert brain.decoder_only and meta["lm_kind"] == "llama" and meta["step"] == 4 and meta["best"]["val_tokens"] > 0
    assert meta["lm"] == str(lm.resolve())
    assert all(torch.equal(brain.lm.state_dict()[k], v) for k, v in before.items())  # the LM did not move
    assert all(k.startswith(TRAINABLE) for k in load_file(str(out / meta["best"]["file"])))
    obs = Observer(root, FeatureFile(root.feature_file()))
    ep = root.episodes("R2R", "train")[0]
    qs = [Query(ep.instr_id, ep.instruction, ep.scan, vp, 0.1) for vp in ep.path[:2]]
    with EmbeddingCache(tmp_path / "cache.h5", brain, obs, mode="a") as cache:
        first = cache.get(qs)
        assert cache.misses == 2 and torch.equal(cache.get(qs[:1])[0], first[0]) and cache.hits == 1
        assert cache.fill(root.episodes("R2R", "train")[:1], k_hops=0, progress=False) > 0
    with torch.no_grad():
        direct, mask = brain.encode(obs.batch([Sample(ep.instruction, ep.scan, ep.path[1], 0.1)]))
    assert first[1].shape == (int(mask.sum()), 32)
    assert torch.allclose(first[1].float(), direct[0, : len(first[1])], atol=1e-2)


def test_atd_policy_trains_on_causal_lm_brains(setup, tmp_path):
    """Stage 2 on decoder-only brains: both brains (one prompt-first) on the tiny LLaMA, their cache, an ATD
    policy trained 2 iterations reading it, and the oracle serving through the same LM's states."""
    root, lm = setup
    args = ["--root", str(root.path), "--dataset", "R2R", "--config", "tiny"]
    dirs = {"state": tmp_path / "state", "imagination": tmp_path / "imagination"}
    for kind, extra in (("state", ["brain.prompt_first=true"]), ("imagination", [])):
        train = ["brain", "train", "--brain", kind, *args, "--lm", str(lm), "--out", str(dirs[kind])]
        assert main([*train, "brain.steps=2", "brain.eval_every=2", *extra]) == 0
        cache = ["brain", "cache", "--brain", str(dirs[kind]), *args[:4], "--out", str(tmp_path / "cache.h5")]
        assert main(cache) == 0
    brains = [f"policy.state_brain={dirs['state']}", f"policy.imagination_brain={dirs['imagination']}"]
    for name, extra in (
        ("atd", [f"policy.brain_cache={tmp_path / 'cache.h5'}"]),
        ("oracle", ["policy.brain_serve=oracle"]),
    ):
        run = ["policy", "train", *args, "--quiet", "--out", str(tmp_path / name), "train.iterations=2"]
        assert main([*run, "policy.brains=both", *brains, *extra]) == 0
        log = [json.loads(x) for x in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
        trained = [r for r in log if r.get("event") == "train"]
        assert trained and all(r["total"] == r["total"] for r in trained)  # (a finite loss, not NaN)
        if name == "atd":
            assert trained[-1]["cache_hit_rate_state"] == trained[-1]["cache_hit_rate_imagination"] == 1.0


# ---- GGUF -> safetensors ----------------------------------------------------------------------------

H, LAYERS, HEADS, KV_HEADS, FF = 16, 2, 2, 1, 32


def _permute(w: np.ndarray, n_head: int) -> np.ndarray:
    """llama.cpp's convert_hf_to_gguf permute of q / k rows (transformers' GGUF loader reverses it)."""
    return w.reshape(n_head, 2, w.shape[0] // n_head // 2, *w.shape[1:]).swapaxes(1, 2).reshape(w.shape)


def write_tiny_gguf(path: Path, seed: int = 0) -> dict[str, np.ndarray]:
    """A random 2-layer LLaMA as an F32 GGUF with a byte-level BPE tokenizer; returns the HF state dict
    (names and layout of ``LlamaForCausalLM``) the file encodes."""
    merges = ["Ġ t", "h e", "Ġt he", "Ġ a", "i n"]
    tokens = [*bytes_to_unicode().values(), *(m.replace(" ", "") for m in merges), "<|endoftext|>"]
    eos = len(tokens) - 1
    rng = np.random.default_rng(seed)

    def rand(*shape):
        return rng.normal(0, 0.5, shape).astype(np.float32)

    head = H // HEADS
    w = gguf.GGUFWriter(str(path), "llama")
    w.add_name("tiny")
    w.add_context_length(64)
    w.add_embedding_length(H)
    w.add_block_count(LAYERS)
    w.add_feed_forward_length(FF)
    w.add_rope_dimension_count(head)
    w.add_head_count(HEADS)
    w.add_head_count_kv(KV_HEADS)
    w.add_layer_norm_rms_eps(1e-5)
    w.add_rope_freq_base(10000.0)
    w.add_file_type(gguf.LlamaFileType.ALL_F32)
    w.add_tokenizer_model("gpt2")
    w.add_tokenizer_pre("gpt2")
    w.add_token_list(tokens)
    w.add_token_types([1] * eos + [3])  # 3: control
    w.add_token_merges(merges)
    w.add_bos_token_id(eos)
    w.add_eos_token_id(eos)
    hf = {"model.embed_tokens.weight": rand(len(tokens), H), "model.norm.weight": 1 + rand(H)}
    w.add_tensor("token_embd.weight", hf["model.embed_tokens.weight"])
    w.add_tensor("output_norm.weight", hf["model.norm.weight"])  # no output.weight: tied embeddings
    for i in range(LAYERS):
        p = f"model.layers.{i}."
        for name, key, value in (
            ("attn_norm", "input_layernorm", 1 + rand(H)),
            ("ffn_norm", "post_attention_layernorm", 1 + rand(H)),
            ("attn_q", "self_attn.q_proj", rand(H, H)),
            ("attn_k", "self_attn.k_proj", rand(KV_HEADS * head, H)),
            ("attn_v", "self_attn.v_proj", rand(KV_HEADS * head, H)),
            ("attn_output", "self_attn.o_proj", rand(H, H)),
            ("ffn_gate", "mlp.gate_proj", rand(FF, H)),
            ("ffn_up", "mlp.up_proj", rand(FF, H)),
            ("ffn_down", "mlp.down_proj", rand(H, FF)),
        ):
            hf[f"{p}{key}.weight"] = value
            stored = {"attn_q": lambda v: _permute(v, HEADS), "attn_k": lambda v: _permute(v, KV_HEADS)}
            w.add_tensor(f"blk.{i}.{name}.weight", stored.get(name, lambda v: v)(value))
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    return hf


def _fake_distribution(site: Path, name: str = "fakepkg", member: str | None = "fakepkg/tiny.gguf") -> None:
    """An installed-looking distribution (``{name}-0.1.dist-info``) whose RECORD lists ``member``; its
    package raises on import."""
    info = site / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    pkg = site / name
    pkg.mkdir()
    (pkg / "__init__.py").write_text("raise ImportError('this package is never imported')\n")
    rows = [f"{name}/__init__.py,,", f"{info.name}/METADATA,,", f"{info.name}/RECORD,,"]
    (info / "RECORD").write_text("\n".join([*rows, *([f"{member},,"] if member else [])]) + "\n")


@pytest.fixture
def fake_source(tmp_path, monkeypatch):
    """Source ``fake``: a tiny GGUF inside a fake distribution on sys.path; the work dir in tmp_path."""
    site = tmp_path / "site"
    _fake_distribution(site)
    hf = write_tiny_gguf(site / "fakepkg" / "tiny.gguf")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("TEXTDREAMER_WORK", str(tmp_path / "work"))
    src = llm_sources.LLMSource("fake", "fakepkg", "0.1", "fakepkg/tiny.gguf", "MIT", "pip install fakepkg==0.1")
    monkeypatch.setitem(llm_sources.SOURCES, "fake", src)
    return site, hf


def test_gguf_converts_to_a_directory_the_one_loader_reads(tmp_path):
    gguf_path = tmp_path / "g" / "tiny.gguf"
    gguf_path.parent.mkdir()
    hf = write_tiny_gguf(gguf_path)
    out = llm_sources.convert_gguf(gguf_path, tmp_path / "conv", "tiny")
    assert json.loads((out / llm_sources.SOURCE_FILE).read_text()) == {
        "name": "tiny",
        "gguf": "tiny.gguf",
        "gguf_fingerprint": llm_sources.gguf_fingerprint(gguf_path),
    }
    assert not list(tmp_path.glob(".tmp-*"))  # written aside, moved into place whole
    bb = load_backbone(out)
    assert isinstance(bb.lm, LlamaForCausalLM) and bb.kind == "llama" and bb.decoder_only and bb.d_model == H
    sd = bb.lm.state_dict()
    assert set(sd) == {*hf, "lm_head.weight"} and torch.equal(sd["lm_head.weight"], sd["model.embed_tokens.weight"])
    for k, v in hf.items():  # the tensors written, q / k un-permuted back to the HF layout
        assert torch.equal(sd[k], torch.from_numpy(v)), k
    ref = AutoModelForCausalLM.from_pretrained(str(gguf_path.parent), gguf_file=gguf_path.name)
    assert all(torch.equal(v, sd[k]) for k, v in ref.state_dict().items())
    assert bb.tokenizer.eos_token == "<|endoftext|>" and bb.tokenizer.pad_token_id is not None
    assert bb.tokenizer.decode(bb.tokenizer("the cat")["input_ids"]) == "the cat"
    ids = torch.tensor([bb.tokenizer("the cat")["input_ids"]])
    with torch.no_grad():
        assert torch.allclose(lm_states(bb.lm, torch.ones_like(ids), input_ids=ids), ref.model(ids).last_hidden_state)


def test_not_a_gguf_is_a_data_error(tmp_path):
    bad = tmp_path / "bad.gguf"
    bad.write_bytes(b"not a gguf at all" * 10)
    with pytest.raises(DataError, match="bad.gguf"):
        llm_sources.convert_gguf(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".tmp-*"))


def test_named_source_found_by_metadata_never_imported(fake_source, tmp_path, monkeypatch, capsys):
    site, hf = fake_source
    assert llm_sources.is_source("fake") and not llm_sources.is_source(str(tmp_path))
    assert llm_sources.gguf_file("fake") == site / "fakepkg" / "tiny.gguf"
    out = llm_sources.source_dir("fake")
    fp = llm_sources.gguf_fingerprint(site / "fakepkg" / "tiny.gguf")
    assert out == tmp_path / "work" / "llm" / f"fake-{fp}" and (out / llm_sources.SOURCE_FILE).is_file()
    assert "converting tiny.gguf" in capsys.readouterr().err

    def no_second_conversion(*_a, **_k):
        raise AssertionError("converted again")

    monkeypatch.setattr(llm_sources, "convert_gguf", no_second_conversion)
    assert llm_sources.source_dir("fake") == out
    bb = load_backbone("fake")  # the one loader takes the source's name
    assert bb.path == out and isinstance(bb.lm, LlamaForCausalLM)
    k = "model.layers.1.self_attn.k_proj.weight"
    assert torch.equal(bb.lm.state_dict()[k], torch.from_numpy(hf[k]))
    assert "fakepkg" not in sys.modules and "converting" not in capsys.readouterr().err


def test_a_member_missing_from_its_package_is_one_data_error(tmp_path, monkeypatch):
    _fake_distribution(tmp_path / "site", "emptypkg", member=None)
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    src = llm_sources.LLMSource("empty", "emptypkg", "0.1", "emptypkg/m.gguf", "MIT", "pip install emptypkg==0.1")
    monkeypatch.setitem(llm_sources.SOURCES, "empty", src)
    with pytest.raises(DataError, match=r"emptypkg 0\.1.*emptypkg/m\.gguf.*pip install emptypkg==0\.1"):
        llm_sources.gguf_file("empty")
    assert "emptypkg" not in sys.modules


def test_an_absent_llm_package_is_one_line(setup, tmp_path, monkeypatch, capsys):
    root, _ = setup
    monkeypatch.setenv("TEXTDREAMER_WORK", str(tmp_path / "work"))
    src = llm_sources.LLMSource(
        "ghost", "textdreamer-ghost-llm", "9.9", "ghost/g.gguf", "MIT", "pip install textdreamer-ghost-llm==9.9"
    )
    monkeypatch.setitem(llm_sources.SOURCES, "ghost", src)
    with pytest.raises(ConfigError, match="textdreamer-ghost-llm is not installed"):
        llm_sources.gguf_file("ghost")
    with pytest.raises(ConfigError, match="textdreamer-ghost-llm"):
        load_backbone("ghost")
    capsys.readouterr()
    args = ["brain", "train", "--brain", "state", "--root", str(root.path), "--dataset", "R2R", "--lm", "ghost"]
    assert main([*args, "--config", "tiny", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "textdreamer-ghost-llm" in err[0] and "pip install textdreamer-ghost-llm==9.9" in err[0]
    assert not (tmp_path / "b" / "state.json").exists() and not (tmp_path / "work").exists()


def test_report_names_the_lm_behind_each_brain(tmp_path):
    """make run's report says which LM each brain runs on: a packaged LLM by its name, else kind + folder."""
    from textdreamer.report import _brain_summary

    for lm, kind, want in (("smollm2", "llama", "smollm2"), (str(tmp_path / "lm" / "15828bdf"), "t5", "t5 15828bdf")):
        d = tmp_path / want.replace(" ", "_")
        d.mkdir()
        best = {"val_loss": 1.0, "val_token_acc": 0.5}
        (d / "state.json").write_text(json.dumps({"step": 3, "best": best, "lm": lm, "lm_kind": kind, "config": {}}))
        assert _brain_summary(d)["lm"] == want


def test_records_per_instruction_orders_runs_of_one_instruction():
    """``brain.records_per_instruction=K``: an epoch is every record once, in runs of <= K of one instruction."""
    from textdreamer.brains.inputs import grouped_order, instruction_groups

    samples = [Sample(f"instr {i % 5}", "s", f"v{i}", 0.0, "t") for i in range(23)]
    order = grouped_order(instruction_groups(samples), 3, np.random.default_rng(0))
    assert sorted(order.tolist()) == list(range(23))
    runs, at = [], 0
    while at < len(order):  # consecutive records of one instruction, cut at 3
        n = 1
        while at + n < len(order) and n < 3 and samples[order[at + n]].instruction == samples[order[at]].instruction:
            n += 1
        runs.append(n)
        at += n
    assert len(runs) <= sum(-(-len(range(k, 23, 5)) // 3) for k in range(5)) + 0 and max(runs) == 3
