"""Stage 2 with the brains: ATD injection (SGCA + MCA), brains switch, LM instruction encoder, brain
states served from the cache, gradients reach policy/SGCA/MCA and never the brains, eval of an ATD run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from atdfixture import atd_overrides, build_brains, one_torch_thread
from textdreamer.checkpoint import read_pointer
from textdreamer.cli import main
from textdreamer.commands.eval import summary_json
from textdreamer.config import load_config
from textdreamer.errors import ConfigError
from textdreamer.eval.scorer import score_file
from textdreamer.policy.atd import ATDInjection, BrainTokens
from textdreamer.train.policy_trainer import PolicyTrainer


@pytest.fixture(scope="module")
def brains(tmp_path_factory):
    """Tiny root with random features, a tiny LM, both brains trained a few steps, and a filled cache."""
    with one_torch_thread():
        yield build_brains(tmp_path_factory.mktemp("atd"))


def _cfg(brains, *extra):
    return load_config("tiny", [*atd_overrides(brains), "train.iterations=2", *extra])


def test_injection_modes_shapes_and_sgca_attention():
    torch.manual_seed(0)
    b, s, h, d = 3, 5, 16, 8
    tokens = BrainTokens(
        torch.randn(b, 4, d),
        torch.tensor([[1, 1, 1, 0]] * b).bool(),
        torch.randn(b, 6, d),
        torch.ones(b, 6, dtype=torch.bool),
    )
    nodes = torch.randn(b, s, h)
    for mode in ("state", "imagination", "both"):
        inj = ATDInjection(mode, d, h, 2, sgca_layers=2)
        inj.record = True
        out = inj(nodes, tokens)
        assert out.shape == (b, s, h) and torch.isfinite(out).all()
        if mode == "both":
            assert len(inj.last_attentions) == 2 and inj.last_attentions[0].shape == (b, 4, 6)
            assert torch.allclose(inj.last_attentions[0].sum(-1), torch.ones(b, 4))
    # the state-only injection ignores the imagination and vice versa
    inj = ATDInjection("state", d, h, 2)
    other = BrainTokens(tokens.state, tokens.state_mask, torch.randn(b, 6, d), tokens.imagine_mask)
    assert torch.equal(inj(nodes, tokens), inj(nodes, other))
    # a padded state token does not change the output
    inj = ATDInjection("state", d, h, 2).eval()
    moved = tokens.state.clone()
    moved[:, 3] += 100.0
    assert torch.allclose(inj(nodes, tokens), inj(nodes, BrainTokens(moved, tokens.state_mask)), atol=1e-6)


def test_brain_dropout_leaves_out_the_brains_for_a_share_of_the_items_in_training_only():
    torch.manual_seed(0)
    b, h, d = 400, 16, 8
    inj = ATDInjection("state", d, h, 2, brain_dropout=0.25)
    tokens = BrainTokens(torch.randn(b, 4, d), torch.ones(b, 4, dtype=torch.bool))
    nodes = torch.randn(b, 3, h)
    left_out = (inj(nodes, tokens) == nodes).all(-1).all(-1)  # MCA is not the identity here (random init)
    assert 0.15 < left_out.float().mean() < 0.35
    assert not (inj.eval()(nodes, tokens) == nodes).all(-1).all(-1).any()  # evaluation: every item has them
    with pytest.raises(ConfigError, match="policy.brain_dropout"):
        load_config("tiny", ["policy.brain_dropout=1.0"])


def test_an_untrained_injection_is_the_identity():
    """GraphPolicy zeroes MCA's output projection after its init: ATD's first logits are the baseline's
    (the same weights otherwise), and one optimizer step makes the injection matter."""
    from textdreamer.policy.model import GraphPolicy

    torch.manual_seed(0)
    cfg = load_config("tiny", ["policy.brains=both"]).policy
    d = 8
    model = GraphPolicy(cfg, 12, 10, injection=ATDInjection("both", d, cfg.hidden_size, cfg.num_heads))
    out = model.injection.mca.out
    assert not out.weight.any() and not out.bias.any()
    tokens = BrainTokens(
        torch.randn(2, 4, d),
        torch.ones(2, 4, dtype=torch.bool),
        torch.randn(2, 6, d),
        torch.ones(2, 6, dtype=torch.bool),
    )
    nodes = torch.randn(2, 5, cfg.hidden_size)
    assert torch.equal(model.injection(nodes, tokens), nodes)
    model.injection(nodes, tokens).square().sum().backward()
    assert out.weight.grad.abs().sum() > 0  # the zero projection still learns
    torch.optim.SGD(model.parameters(), lr=0.1).step()
    assert not torch.equal(model.injection(nodes, tokens), nodes)


def test_stage2_gradients_reach_policy_sgca_mca_never_brains(brains, tmp_path):
    root = brains[0]
    trainer = PolicyTrainer(_cfg(brains, "policy.text_encoder=lm"), root, "R2R", tmp_path / "run", progress=False)
    inj = trainer.model.injection
    assert isinstance(inj, ATDInjection) and inj.sgca is not None
    before = {k: {n: p.detach().clone() for n, p in b.named_parameters()} for k, b in trainer.brains.brains.items()}
    eps = trainer.train_eps[:2]
    trainer.texts.add([(e.instr_id, e.instruction) for e in eps])
    # MCA's output projection starts at zero (the injection is the identity): one step, then the gradients
    trainer.optimizer.zero_grad()
    trainer.losses(eps)["total"].backward()
    assert inj.mca.out.weight.grad.abs().sum() > 0
    trainer.optimizer.step()
    trainer.optimizer.zero_grad()
    trainer.losses(eps)["total"].backward()
    named = dict(trainer.model.named_parameters())
    for prefix in (
        "injection.sgca.",
        "injection.mca.",
        "injection.state_in.",
        "injection.imagine_in.",
        "layers.0.",
        "panorama.",
    ):
        grads = [p.grad for n, p in named.items() if n.startswith(prefix)]
        assert grads and any(g is not None and g.abs().sum() > 0 for g in grads), prefix
    assert len(inj.sgca.layers) == 1  # one residual_ln layer by default: its temperature learns too
    assert named["injection.sgca.layers.0.log_tau"].grad.abs() > 0
    for kind, brain in trainer.brains.brains.items():
        assert not brain.training
        for n, p in brain.named_parameters():
            assert not p.requires_grad and p.grad is None, (kind, n)
    trainer.optimizer.step()
    for kind, brain in trainer.brains.brains.items():
        for n, p in brain.named_parameters():
            assert torch.equal(p, before[kind][n]), (kind, n)
    assert not any(n.startswith("brain") for n in named)  # the brains are not part of the policy
    assert trainer.texts.dim == trainer.brains.dim  # the instruction went through the LM encoder
    trainer.brains.close()


def test_atd_run_hits_cache_and_evaluates(brains, tmp_path, capsys):
    root = brains[0]
    run = tmp_path / "run"
    PolicyTrainer(_cfg(brains, "train.log_every=1"), root, "R2R", run, progress=False).run()
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in recs if r["event"] == "train"]
    assert train and 0 < train[-1]["cache_hit_rate_state"] <= 1 and 0 < train[-1]["cache_hit_rate_imagination"] <= 1
    ckpt_weights = load_file(str(run / "ckpt" / "iter_0000002" / "model.safetensors"))
    assert any(k.startswith("injection.sgca.") for k in ckpt_weights)
    assert not any("qformer" in k for k in ckpt_weights)
    capsys.readouterr()
    rc = main(
        [
            "eval",
            "--root",
            str(root.path),
            "--dataset",
            "R2R",
            "--split",
            "val_unseen",
            "--agent",
            str(run),
            "--json",
            "--out",
            str(tmp_path / "preds.json"),
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == len(root.episodes("R2R", "val_unseen"))
    # zero-shot cross-dataset: the R2R-trained ATD on REVERIE (success = target object visible)
    rc = main(
        [
            "eval",
            "--root",
            str(root.path),
            "--dataset",
            "REVERIE",
            "--split",
            "val_unseen",
            "--agent",
            str(run),
            "--json",
            "--out",
            str(tmp_path / "rev.json"),
        ]
    )
    assert rc == 0
    rev = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rev["episodes"] == len(root.episodes("REVERIE", "val_unseen"))
    # the printed summary is the score of the trajectories written; success implies oracle success
    assert rev == summary_json(score_file(root, "REVERIE", "val_unseen", tmp_path / "rev.json")[0])
    assert rev["SR"] <= rev["OSR"]


def test_run_before_sgca_form_loads_and_resumes_as_residual_ln(brains, tmp_path):
    """A run stored without policy.sgca_form (trained with LN(query + A V), learnable tau) rebuilds that
    SGCA on load; resuming it with other SGCA keys names the keys that differ, with its own it resumes."""
    from textdreamer.agents.policy import load_policy_agent
    from textdreamer.policy.atd import CosineCrossAttentionLayer

    root, run = brains[0], tmp_path / "run"
    old = ["policy.sgca_form=residual_ln", "policy.sgca_layers=1"]
    PolicyTrainer(_cfg(brains, *old, "train.val_every=0"), root, "R2R", run, progress=False).run()
    for f in [run / "run.json", *run.glob("ckpt/*/meta.json")]:  # as written before the key existed
        d = json.loads(f.read_text())
        (d["config"] if "config" in d else d)["policy"].pop("sgca_form")
        f.write_text(json.dumps(d))
    agent = load_policy_agent(run, root)
    assert agent.cfg.sgca_form == "residual_ln" and agent.cfg.sgca_layers == 1
    layers = agent.model.injection.sgca.layers
    assert len(layers) == 1 and isinstance(layers[0], CosineCrossAttentionLayer)
    agent.brains.close()
    with pytest.raises(ConfigError, match=r"policy\.sgca_layers, policy\.sgca_form"):
        paper = ("policy.sgca_form=paper", "policy.sgca_layers=4", "train.iterations=3")
        PolicyTrainer(_cfg(brains, *paper), root, "R2R", run, progress=False).run(resume=True)
    res = PolicyTrainer(_cfg(brains, *old, "train.iterations=3", "train.val_every=0"), root, "R2R", run, progress=False)
    assert res.run(resume=True)["iteration"] == 3


def test_recompute_serving_matches_cache(brains, tmp_path):
    root = brains[0]
    a = PolicyTrainer(_cfg(brains), root, "R2R", tmp_path / "a", progress=False)
    b = PolicyTrainer(_cfg(brains, "policy.brain_serve=recompute"), root, "R2R", tmp_path / "b", progress=False)
    env_obs = a.env.reset(a.train_eps[:3])
    ta, _ = a.brains(env_obs)
    tb, _ = b.brains(env_obs)
    # both brain kinds: the cached states (float16) equal the recomputed ones, and the cache served every
    # query from its entries (a miss would be recomputed too and make the comparison vacuous)
    for field in ("state", "imagine"):
        cached, fresh = getattr(ta, field), getattr(tb, field)
        assert cached.shape == fresh.shape and cached.shape[0] == 3, field
        assert torch.equal(getattr(ta, f"{field}_mask"), getattr(tb, f"{field}_mask")), field
        assert torch.allclose(cached, fresh, atol=2e-2), field
    assert a.brains.stats() == {k: {"hits": 3, "misses": 0, "hit_rate": 1.0} for k in ("state", "imagination")}
    assert b.brains.stats() == {}  # recompute opens no cache
    # the two brains are different models: their states differ (a mix-up of the kinds would not)
    n = min(ta.state.shape[1], ta.imagine.shape[1])
    assert not torch.allclose(ta.state[:, :n], ta.imagine[:, :n], atol=2e-2)
    a.brains.close()
    b.brains.close()


def test_brain_rows_queries_serves_the_query_positions(brains, tmp_path):
    """policy.brain_rows=queries: each brain's first num_queries rows of E_t, the same values as all rows."""
    root = brains[0]
    a = PolicyTrainer(_cfg(brains), root, "R2R", tmp_path / "a", progress=False)
    q = PolicyTrainer(_cfg(brains, "policy.brain_rows=queries"), root, "R2R", tmp_path / "q", progress=False)
    obs = a.env.reset(a.train_eps[:3])
    ta, tq = a.brains(obs)[0], q.brains(obs)[0]
    for field, kind in (("state", "state"), ("imagine", "imagination")):
        n = q.brains.brains[kind].num_queries
        assert getattr(ta, field).shape[1] > n and getattr(tq, field).shape == (3, n, getattr(ta, field).shape[2])
        assert torch.equal(getattr(tq, field), getattr(ta, field)[:, :n]) and getattr(tq, f"{field}_mask").all()
    a.brains.close()
    q.brains.close()
    with pytest.raises(ConfigError, match="policy.brain_rows"):
        PolicyTrainer(_cfg(brains, "policy.brain_rows=prompt"), root, "R2R", tmp_path / "p", progress=False)


@pytest.mark.parametrize(
    "override,match",
    [
        ("policy.brains=left", "policy.brains"),
        ("policy.state_brain=", "policy.state_brain"),
        ("policy.brain_serve=sometimes", "policy.brain_serve"),
    ],
)
def test_bad_brain_config(brains, tmp_path, override, match):
    with pytest.raises(ConfigError, match=match):
        PolicyTrainer(_cfg(brains, override), brains[0], "R2R", tmp_path / "run", progress=False)


def test_pooled_brain_tokens_are_segment_means():
    from textdreamer.policy.atd import pool_tokens

    x = torch.arange(2 * 5 * 1, dtype=torch.float32).reshape(2, 5, 1)
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0]]).bool()
    pooled, pmask = pool_tokens(x, mask, 3)
    # row 0: 5 tokens -> segments {0,1} {2,3} {4}; row 1: 2 tokens -> {5} {6} and one empty segment
    assert pooled[0, :, 0].tolist() == [0.5, 2.5, 4.0] and pmask[0].tolist() == [True, True, True]
    assert pooled[1, :2, 0].tolist() == [5.0, 6.0] and pmask[1].tolist() == [True, True, False]
    # the injection with pooling: SGCA attends P pooled state segments over P imagination segments
    torch.manual_seed(0)
    tokens = BrainTokens(
        torch.randn(3, 9, 8),
        torch.ones(3, 9, dtype=torch.bool),
        torch.randn(3, 7, 8),
        torch.ones(3, 7, dtype=torch.bool),
    )
    inj = ATDInjection("both", 8, 16, 2, brain_tokens=4)
    inj.record = True
    assert inj(torch.randn(3, 5, 16), tokens).shape == (3, 5, 16)
    assert inj.last_attentions[0].shape == (3, 4, 4)
    with pytest.raises(ValueError, match="brain_tokens"):
        ATDInjection("both", 8, 16, 2, brain_tokens=-1)


def test_oracle_step_nearest_path_step_in_hops_later_on_ties(tmp_path):
    from textdreamer.agents.oracle_source import oracle_step
    from textdreamer.data.root import DatasetRoot
    from tinyroot import make_tiny_root

    g = DatasetRoot(make_tiny_root(tmp_path / "root")).graph("scanA")  # 3x2 grid a0..a5
    path = [g.idx(v) for v in ("a0", "a1", "a2", "a5")]
    assert [oracle_step(g.hops, path, g.idx(v)) for v in ("a0", "a1", "a2", "a5")] == [0, 1, 2, 3]  # on the path
    assert oracle_step(g.hops, path, g.idx("a3")) == 0  # 1 hop from a0, 2 from a1
    assert oracle_step(g.hops, path, g.idx("a4")) == 3  # 1 hop from a1 and a5: the later step
    assert oracle_step(g.hops, [g.idx("a0"), g.idx("a1"), g.idx("a0")], g.idx("a0")) == 2  # passed twice


def test_oracle_serving_encodes_the_label_texts(brains, tmp_path):
    from textdreamer.agents.oracle_source import StateTexts
    from textdreamer.brains.backbone import load_backbone
    from textdreamer.brains.labels import labels_path, read_labels

    root, lm, _, _ = brains
    tr = PolicyTrainer(_cfg(brains, "policy.brain_serve=oracle"), root, "R2R", tmp_path / "o", progress=False)
    src = tr.brains.oracle
    assert tr.brains.dim == src.dim and not tr.brains.brains  # no brain weights are loaded
    backbone = load_backbone(lm)

    def direct(text):  # the frozen LM encoder on the text alone: [L, d_lm]
        enc = backbone.tokenizer([text], return_tensors="pt")
        return backbone.lm.get_encoder()(**enc).last_hidden_state[0]

    labels = {
        kind: {r["key"]: r["target"] for r in read_labels(labels_path(root, kind, "train"))}
        for kind in ("state", "imagination")
    }
    ep = next(e for e in tr.train_eps if e.path[:3] == ["a0", "a1", "a2"])
    obs = tr.env.reset([ep])  # step 0: on the path, heading = the label's
    tok, _ = tr.brains(obs)
    for kind, hidden, mask in (("state", tok.state, tok.state_mask), ("imagination", tok.imagine, tok.imagine_mask)):
        want = direct(labels[kind][f"R2R:{ep.instr_id}:0"])
        assert hidden.shape == (1, want.shape[0], src.dim) and mask.all()
        assert torch.allclose(hidden[0], want, atol=1e-5)
    assert tr.brains.generate(obs)["state"] == [labels["state"][f"R2R:{ep.instr_id}:0"]]
    obs = tr.env.step(["a3"])
    obs = tr.env.step(["a4"])  # off the path: 1 hop from steps 1 (a1) and 3 (a5): step 3's label
    both, _ = tr.brains([obs[0], tr.env.reset([ep])[0]])
    assert labels["state"][f"R2R:{ep.instr_id}:3"] != labels["state"][f"R2R:{ep.instr_id}:1"]
    want = direct(labels["state"][f"R2R:{ep.instr_id}:3"])
    assert torch.allclose(both.state[0, : want.shape[0]], want, atol=1e-5) and both.state_mask[0].sum() == len(want)
    assert src.encoders["state"].hits >= 1  # step 0's state text came from the memo
    # a step without a labels record (val_seen is not collected) is made by the teacher that wrote them
    made = StateTexts(root, "R2R", src.state_texts.views)
    made.labels = {}
    assert [made(ep, t) for t in range(len(ep.path))] == [
        labels["state"][f"R2R:{ep.instr_id}:{t}"] for t in range(len(ep.path))
    ]


def test_atd_starts_from_a_trained_baseline(brains, tmp_path):
    """train.init_from copies every policy tensor of the baseline into ATD; only the injection is new.
    A run of another size is refused in one line naming the key."""
    root = brains[0]
    base = tmp_path / "base"
    PolicyTrainer(load_config("tiny", ["train.iterations=1"]), root, "R2R", base, progress=False).run()
    best = read_pointer(base)["best"]
    src = load_file(str(base / best / "model.safetensors"))
    atd = PolicyTrainer(_cfg(brains, "train.seed=3"), root, "R2R", tmp_path / "atd", progress=False)
    got = atd.init_weights(base)
    own = atd.model.state_dict()
    assert sorted(got["copied"]) == sorted(src) and got["new"]
    assert all(k.startswith("injection.") for k in got["new"])
    assert all(torch.equal(own[k], src[k]) for k in src)
    # run() applies it on a fresh start: with a negligible learning rate the trained ATD keeps the baseline's tensors
    out = tmp_path / "atd_run"
    cfg = _cfg(brains, f"train.init_from={base}", "train.seed=3", "train.lr=1e-12", "train.warmup_iters=0")
    PolicyTrainer(cfg, root, "R2R", out, progress=False).run()
    trained = load_file(str(out / read_pointer(out)["last"] / "model.safetensors"))
    assert all(torch.allclose(trained[k], src[k], atol=1e-6) for k in src)
    wide = PolicyTrainer(
        load_config("tiny", [f"train.init_from={base}", "policy.hidden_size=48", "policy.num_heads=2"]),
        root,
        "R2R",
        tmp_path / "wide",
        progress=False,
    )
    with pytest.raises(ConfigError, match=r"^config key train.init_from: .*has shape"):
        wide.init_weights(base)


def test_an_atd_run_resumes_with_its_brains_moved_but_not_with_other_brains(brains, tmp_path):
    """The run records its brains' digests: moved brain folders resume, other brains are refused."""
    import shutil

    root, _, dirs, _ = brains
    out = tmp_path / "run"
    PolicyTrainer(_cfg(brains), root, "R2R", out, progress=False).run()
    moved = {k: tmp_path / "moved" / k for k in dirs}
    for k, d in dirs.items():
        shutil.copytree(d, moved[k])
    where = [f"policy.state_brain={moved['state']}", f"policy.imagination_brain={moved['imagination']}"]
    cfg = load_config("tiny", [*atd_overrides(brains)[:1], *where, "train.iterations=3"])
    res = PolicyTrainer(cfg, root, "R2R", out, progress=False).run(resume=True)
    assert res["iteration"] == 3
    swapped = [f"policy.state_brain={moved['imagination']}", f"policy.imagination_brain={moved['state']}"]
    cfg = load_config("tiny", [*atd_overrides(brains)[:1], *swapped, "train.iterations=4"])
    with pytest.raises(ConfigError, match=r"other settings \(policy.state_brain, policy.imagination_brain\)"):
        PolicyTrainer(cfg, root, "R2R", out, progress=False).run(resume=True)


def test_brains_naming_their_lm_relative_to_themselves_serve_the_oracle_and_the_text_encoder(
    brains, tmp_path, monkeypatch
):
    """A saved agent's brains record ``lm`` as ``../../lm/{fp}`` (relative to the brain directory, not to
    the working directory): the oracle, the LM instruction encoder and a blind twin find it from anywhere."""
    import shutil

    from textdreamer.agents.oracle_source import OracleSource
    from textdreamer.brains.trained import STATE
    from textdreamer.policy.instruction import lm_of_brains

    root, lm, dirs, _ = brains
    agent = tmp_path / "agent"
    fp = json.loads((dirs["state"] / STATE).read_text())["lm_fingerprint"]
    shutil.copytree(lm, agent / "lm" / fp)
    moved = {}
    for kind, d in dirs.items():
        moved[kind] = agent / "brains" / kind
        shutil.copytree(d, moved[kind], ignore=shutil.ignore_patterns("cache.h5*"))
        meta = json.loads((moved[kind] / STATE).read_text())
        (moved[kind] / STATE).write_text(json.dumps({**meta, "lm": f"../../lm/{fp}"}))
    monkeypatch.chdir(tmp_path)  # ../../lm/{fp} from here is not the LM
    src = OracleSource({k: str(v) for k, v in moved.items()}, root)
    assert src.encoders["state"] is src.encoders["imagination"] and src.dim > 0
    cfg = load_config("tiny", [f"policy.state_brain={moved['state']}"]).policy
    assert Path(lm_of_brains(cfg)).resolve() == (agent / "lm" / fp).resolve()
    from textdreamer.ablate import train_blind_twin

    assert train_blind_twin(moved["state"], tmp_path / "twin", root.path, "R2R") == "trained"
    assert json.loads((tmp_path / "twin" / STATE).read_text())["lm_fingerprint"] == fp


def test_atd_of_a_seed_starts_with_the_baseline_weights_and_decisions_of_that_seed(brains, tmp_path):
    """The injection draws from a forked RNG and is initialised last, and its MCA output is zero: a
    seed's ATD policy and baseline have equal initial tensors (but the injection's) and equal first logits."""
    root = brains[0]
    base = PolicyTrainer(load_config("tiny", ["train.iterations=2"]), root, "R2R", tmp_path / "b", progress=False)
    atd = PolicyTrainer(_cfg(brains, "policy.text_encoder=minilm"), root, "R2R", tmp_path / "a", progress=False)
    own, other = base.model.state_dict(), atd.model.state_dict()
    assert set(other) - set(own) and all(k.startswith("injection.") for k in set(other) - set(own))
    assert all(torch.equal(own[k], other[k]) for k in own)
    ep = atd.train_eps[0]
    for tr in (base, atd):
        tr.texts.add([(ep.instr_id, ep.instruction)])
        tr.model.eval()
    first = [tr.agent.decode(tr.env, [ep])[ep.instr_id] for tr in (base, atd)]
    assert first[0] == first[1]  # the same greedy walk (its logits equal at every step)
    atd.brains.close()


def test_injection_lr_scale_gives_the_injection_its_own_learning_rate(brains, tmp_path):
    """train.injection_lr_scale: the injection's parameters (SGCA, MCA, projections) learn at lr * scale,
    the rest at lr; at 1 the optimizer keeps its two groups (the layout of stored optimizer states)."""
    root = brains[0]
    plain = PolicyTrainer(_cfg(brains), root, "R2R", tmp_path / "a", progress=False)
    assert len(plain.optimizer.param_groups) == 2
    tr = PolicyTrainer(_cfg(brains, "train.injection_lr_scale=0.1"), root, "R2R", tmp_path / "b", progress=False)
    lr = tr.tc.lr
    group_lr = {id(p): g["initial_lr"] for g in tr.optimizer.param_groups for p in g["params"]}
    named = dict(tr.model.named_parameters())
    assert len(group_lr) == len(named)  # every parameter is in exactly one group
    for n, p in named.items():
        assert group_lr[id(p)] == pytest.approx(lr * (0.1 if n.startswith("injection.") else 1.0)), n
    with pytest.raises(ConfigError, match="train.injection_lr_scale"):
        load_config("tiny", ["train.injection_lr_scale=0"])
    plain.brains.close()
    tr.brains.close()
