"""The Q-Former alignment stage before the LM steps (``brain.align_steps``, brains/align.py): its target
summaries, its loss, pose retrieval, the blind twin's limit, and ``brain train`` running it first."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from textdreamer.brain_config import BrainConfig
from textdreamer.brains.align import (
    TargetEmbedder,
    align_logits,
    align_qformer,
    grouped_batches,
    lm_pose_retrieval,
    pose_rank_loss,
    pose_retrieval,
    query_summaries,
    word_loss,
)
from textdreamer.brains.backbone import load_backbone
from textdreamer.brains.brain import make_brain
from textdreamer.brains.inputs import Observer, Sample
from textdreamer.brains.testing import save_tiny_llama
from textdreamer.brains.text import fields
from textdreamer.brains.trained import load_brain
from textdreamer.checkpoint import MODEL_FILE, read_tensors
from textdreamer.cli import main
from textdreamer.config import compatible, load_config
from textdreamer.data.features import FeatureFile
from textdreamer.train.brain_trainer import _load_records, _samples
from tinyroot import labelled_tiny_root

DIM = 16


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def setup(tmp_path_factory, one_thread):
    base = tmp_path_factory.mktemp("align")
    root = labelled_tiny_root(base / "root", DIM, ("state",))
    return root, save_tiny_llama(base / "llama"), Observer(root, FeatureFile(root.feature_file()))


def _brain(lm, *ov):
    cfg = load_config("tiny", ["brain.max_prompt_tokens=400", *ov]).brain
    return make_brain("state", load_backbone(lm), cfg, DIM), cfg


def _train_args(root, lm, out) -> list[str]:
    """``brain train``'s arguments on the tiny root and LM (the brain and overrides follow)."""
    return ["--root", str(root.path), "--dataset", "R2R", "--lm", str(lm), "--config", "tiny", "--out", str(out)]


def _refused_then_trained(capsys, args: list[str], ov: list[str], error: str, fix: list[str]) -> None:
    """``brain train`` with ``ov`` is one config error (exit 2) naming ``error``; with ``fix`` added it trains."""
    assert main(["brain", "train", "--brain", "state", *args, *ov]) == 2
    assert error in capsys.readouterr().err
    assert main(["brain", "train", "--brain", "state", *args, *ov, *fix]) == 0


def _records(root, split):
    return _samples(_load_records(root, "R2R", "state", split))


def test_runs_written_before_the_align_keys_still_resume():
    now = dataclasses.asdict(BrainConfig())
    before = {k: v for k, v in now.items() if not k.startswith("align_")}
    assert compatible(before, now)
    assert not compatible(before, {**now, "align_steps": 10})  # switching it on is a new run


def test_target_summary_is_the_centred_mean_of_the_lms_token_embeddings(setup):
    _, lm, _ = setup
    brain, _ = _brain(lm)
    embed = TargetEmbedder(brain)
    table = brain.lm.get_input_embeddings().weight
    ids = brain.tokenizer("now: go left", add_special_tokens=False)["input_ids"]
    got = embed(["now: go left", "now: go left", "done: stairs"])
    assert got.shape == (3, table.shape[1]) and not got.requires_grad
    assert torch.allclose(got[0], table[ids].mean(0) - table.mean(0), atol=1e-6)
    assert torch.equal(got[0], got[1]) and not torch.allclose(got[0], got[2])


def test_batches_are_runs_of_one_instruction_and_every_record_once_an_epoch(setup):
    root, _, _ = setup
    train = _records(root, "train")
    k, bs = 3, 6
    per_epoch = len(train) // bs
    it = grouped_batches(train, k, bs, seed=0)
    seen = [s for _ in range(per_epoch) for s in next(it)]
    assert len({id(s) for s in seen}) == len(seen)  # no record twice within an epoch
    runs = 0  # consecutive records share their instruction in runs of at most k
    for a, b in zip(seen, seen[1:]):
        runs += a.instruction != b.instruction
    assert runs < len(seen) - 1  # runs longer than one record exist
    again = grouped_batches(train, k, bs, seed=0)
    assert [s.target for s in next(again)] == [s.target for s in seen[:bs]]  # seeded


def test_alignment_lowers_its_loss_and_leaves_the_lm_alone(setup):
    root, lm, obs = setup
    brain, cfg = _brain(
        lm, "brain.align_steps=30", "brain.align_batch_size=8", "brain.lr=3e-3", "brain.align_through_projection=true"
    )
    lm_before = {k: v.clone() for k, v in brain.lm.state_dict().items()}
    train, val = _records(root, "train"), _records(root, "val_seen")
    recs = []
    torch.manual_seed(0)
    samples = train[:8]
    embed = TargetEmbedder(brain)
    unique = list(dict.fromkeys(s.target for s in samples))
    cols = torch.tensor([unique.index(s.target) for s in samples])
    scale = torch.tensor(2.0)

    def loss_now():
        brain.eval()
        with torch.no_grad():
            return torch.nn.functional.cross_entropy(
                align_logits(brain, obs.batch(samples), embed(unique), scale), cols
            )

    before = loss_now()
    result = align_qformer(brain, obs, train, val, cfg, recs.append)
    assert loss_now() < before
    assert all(torch.equal(v, lm_before[k]) for k, v in brain.lm.state_dict().items())
    assert result["steps"] == 30 and recs[-1]["align_val"] == result["val"]
    assert [r["align_step"] for r in recs[:-1]] == [30] and recs[0]["align_loss"] > 0
    v = result["val"]
    assert v["records"] > 0 and 0 < v["pose_chance"] < 1 and 0 <= v["pose_acc"] <= 1


def test_the_default_head_is_the_stages_alone(setup):
    root, lm, obs = setup
    brain, cfg = _brain(lm, "brain.align_steps=5", "brain.align_batch_size=8", "brain.lr=3e-3")
    before = {k: v.clone() for k, v in brain.trainable_state_dict().items()}
    align_qformer(brain, obs, _records(root, "train"), _records(root, "val_seen"), cfg)
    after = brain.trainable_state_dict()
    assert after.keys() == before.keys()  # nothing of the head is kept
    assert all(torch.equal(after[k], before[k]) for k in after if k.startswith("language_projection."))
    assert not torch.equal(after["query_tokens"], before["query_tokens"])


def test_a_blind_twin_gives_every_pose_of_an_instruction_one_summary(setup):
    root, lm, obs = setup
    brain, _ = _brain(lm, "brain.zero_visual=true")
    brain.eval()
    ep = root.episodes("R2R", "val_seen")[0]
    samples = [Sample(ep.instruction, ep.scan, vp, 0.5 * i, f"now: step {i}") for i, vp in enumerate(ep.path)]
    with torch.no_grad():
        z = brain.queries(obs.batch(samples)).mean(1)
    assert torch.allclose(z, z[:1].expand_as(z), atol=1e-5)
    # so it retrieves one target for all of them: right for one pose of each instruction at best
    r = pose_retrieval(brain, obs, samples, TargetEmbedder(brain), batch=4)
    assert r["records"] == len(samples) and r["pose_acc"] == pytest.approx(1 / len(samples), abs=1e-4)
    assert r["pose_chance"] == pytest.approx(1 / len(samples), abs=1e-4) and r["pose_acc"] <= r["blind_ceiling"]


def test_brain_train_aligns_first_then_takes_the_lm_steps(setup, tmp_path):
    root, lm, _ = setup
    out = tmp_path / "brain"
    args = _train_args(root, lm, out)
    ov = ["brain.steps=2", "brain.eval_every=2", "brain.align_steps=4", "brain.align_batch_size=4"]
    assert main(["brain", "train", "--brain", "state", *args, *ov]) == 0
    lines = [json.loads(x) for x in (out / "align.jsonl").read_text().splitlines()]
    assert lines[-1]["align_step"] == 4 and "pose_acc" in lines[-1]["align_val"]
    brain, meta = load_brain(out)
    assert meta["step"] == 2 and meta["align"]["steps"] == 4 and meta["align"]["val"] == lines[-1]["align_val"]
    # a resumed run does not align again: its weights come from the checkpoint
    (out / "align.jsonl").unlink()
    assert main(["brain", "train", "--brain", "state", *args, *ov, "--resume"]) == 0
    assert not (out / "align.jsonl").exists()


def test_pose_rank_loss_by_hand(setup):
    """brain.rank_weight's loss: the own targets' token CE equals the brain's loss; the rank term is the CE of
    each record's own target among its instruction's distinct targets in the batch, scored by -target_nll per token;
    a record alone with its target is left out; the rank term alone reaches the queries."""
    root, lm, obs = setup
    brain, _ = _brain(lm)
    brain.eval()
    a, b = root.episodes("R2R", "train")[:2]
    samples = [
        Sample(a.instruction, a.scan, a.path[0], 0.0, "now: walk ahead"),
        Sample(a.instruction, a.scan, a.path[1], 1.0, "now: turn left"),
        Sample(a.instruction, a.scan, a.path[2], 2.0, "now: walk ahead"),
        Sample(b.instruction, b.scan, b.path[0], 0.0, "now: stop"),
    ]
    inp = obs.batch(samples)
    r = pose_rank_loss(brain, inp)
    with torch.no_grad():
        assert r["lm"].item() == pytest.approx(float(brain(inp)), rel=1e-5)
        cands = ["now: walk ahead", "now: turn left"]
        lengths = torch.tensor([len(r) for r in brain._target_rows(cands)], dtype=torch.float32)
        nll = [
            brain.target_nll(obs.batch([dataclasses.replace(s, target=t) for t in cands])) / lengths
            for s in samples[:3]
        ]
    own = [0, 1, 0]
    want = [float(-torch.log_softmax(-n, 0)[k]) for n, k in zip(nll, own)]
    assert r["rank"].item() == pytest.approx(sum(want) / 3, rel=1e-4)
    assert float(r["rank_acc"]) == pytest.approx(sum(int(n.argmin()) == k for n, k in zip(nll, own)) / 3)
    brain.zero_grad()
    r["rank"].backward()
    assert float(brain.query_tokens.grad.norm()) > 0


def test_lm_pose_retrieval_of_a_blind_twin_is_within_its_ceiling(setup):
    root, lm, obs = setup
    brain, _ = _brain(lm, "brain.zero_visual=true")
    val = _records(root, "val_unseen")
    r = lm_pose_retrieval(brain, obs, val, val, batch=8)
    multi = {s.instruction for s in val if len({t.target for t in val if t.instruction == s.instruction}) > 1}
    assert r["pose_rank_records"] == sum(s.instruction in multi for s in val) > 0
    assert 0 <= r["pose_rank_acc"] <= r["blind_ceiling"] <= 1


def test_brain_train_with_the_rank_loss(setup, tmp_path, capsys):
    root, lm, _ = setup
    out = tmp_path / "brain"
    ov = ["brain.steps=2", "brain.eval_every=2", "brain.rank_weight=1", "brain.batch_size=4"]
    error = "brain.rank_weight needs brain.records_per_instruction >= 2"
    _refused_then_trained(capsys, _train_args(root, lm, out), ov, error, ["brain.records_per_instruction=2"])
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert any("rank_loss" in x for x in lines)
    _, meta = load_brain(out)
    assert 0 <= meta["best"]["pose_rank_acc"] <= 1 and meta["best"]["pose_rank_records"] >= 0


def test_freeze_aligned_trains_w_p_alone_after_the_alignment(setup, tmp_path, capsys):
    """brain.freeze_aligned: the LM steps move W_p and nothing the alignment trained; without an alignment it is
    a one-line config error."""
    root, lm, _ = setup
    out = tmp_path / "brain"
    ov = ["brain.steps=2", "brain.eval_every=1", "brain.freeze_aligned=true", "brain.lr=1e-2"]
    error = "brain.freeze_aligned needs brain.align_steps > 0"
    _refused_then_trained(
        capsys, _train_args(root, lm, out), ov, error, ["brain.align_steps=4", "brain.align_batch_size=4"]
    )
    first, second = (read_tensors(out / "ckpt" / f"step_{s:07d}" / MODEL_FILE) for s in (1, 2))
    moved = {k for k in first if not torch.equal(first[k], second[k])}
    assert moved and all(k.startswith("language_projection.") for k in moved)
    assert any(k.startswith("qformer.") for k in first) and "query_tokens" in first


def test_word_loss_by_hand_and_the_alignment_lowers_it(setup):
    """brain.align_words: per record, the mean over its target's distinct tokens of -log of the soft words' mixed
    token distribution (the last 2 of 4 queries); align_qformer lowers it (on the records it trains on) and leaves the LM alone."""
    root, lm, obs = setup
    brain, cfg = _brain(
        lm,
        "brain.soft_words=2",
        "brain.align_words=true",
        "brain.align_steps=30",
        "brain.align_batch_size=8",
        "brain.lr=3e-3",
    )
    lm_before = {k: v.clone() for k, v in brain.lm.state_dict().items()}
    train, val = _records(root, "train"), _records(root, "val_seen")
    inp = obs.batch(train[:8])
    brain.eval()
    with torch.no_grad():
        loss, recall = word_loss(brain, inp)
        q = brain.language_projection(brain.qformer_queries(inp))[:, -2:]  # the 2 soft words of 4 queries
        p = torch.softmax(q @ brain.lm.get_input_embeddings().weight.T, -1).mean(1)  # [B, V]
        rows = [sorted(set(brain.tokenizer(s.target, add_special_tokens=False)["input_ids"])) for s in train[:8]]
        want = sum(-p[b, ids].log().mean() for b, ids in enumerate(rows)) / len(rows)
    assert float(loss) == pytest.approx(float(want), rel=1e-4) and 0 <= recall <= 1
    with torch.no_grad():  # brain.align_words_field=now: the tokens of each target's now clause alone
        now = [fields(s.target)["now"] for s in train[:8]]
        rows = [sorted(set(brain.tokenizer(t, add_special_tokens=False)["input_ids"])) for t in now]
        want_now = sum(-p[b, ids].log().mean() for b, ids in enumerate(rows)) / len(rows)
        assert float(word_loss(brain, inp, "now")[0]) == pytest.approx(float(want_now), rel=1e-4)
    recs = []
    align_qformer(brain, obs, train, val, cfg, recs.append)
    brain.eval()
    with torch.no_grad():
        after, recall_after = word_loss(brain, inp)
    assert float(after) < float(loss) and recall_after >= recall
    assert all(torch.equal(v, lm_before[k]) for k, v in brain.lm.state_dict().items())
    assert "pose_acc" in recs[-1]["align_val"]
    with torch.no_grad():  # the alignment's pose retrieval reads the soft words alone
        assert torch.allclose(query_summaries(brain, inp, soft_only=True), brain.queries(inp)[:, -2:].mean(1))


def test_align_words_needs_soft_words_and_an_alignment(setup, tmp_path, capsys):
    root, lm, _ = setup
    ov = [
        "brain.steps=1",
        "brain.eval_every=1",
        "brain.align_words=true",
        "brain.align_steps=2",
        "brain.align_batch_size=4",
    ]
    error = "brain.align_words needs brain.soft_words > 0 and brain.align_steps > 0"
    _refused_then_trained(capsys, _train_args(root, lm, tmp_path / "brain"), ov, error, ["brain.soft_words=2"])
