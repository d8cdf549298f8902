"""The attention forward path checked by number: ``MultiHeadAttention`` (its fused forward and its
``scores``) against ``torch.nn.MultiheadAttention`` with the same weights copied across and against the
formula softmax(q k^T / sqrt(d) + bias) v written out; GASA (Eq. 9, the distance term in the logits)
and MCA (Eq. 8, ``V + MCA(LN(V), T)`` over the brains' tokens, SGCA's output in ``both``) through it."""

from __future__ import annotations

import math

import pytest
import torch

from textdreamer.policy.atd import ATDInjection, BrainTokens
from textdreamer.policy.model import GASA, DistanceBias, MultiHeadAttention, additive_mask

H, HEADS = 12, 3


def _randomized(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every parameter drawn afresh (biases too, and MCA's zero-initialised output projection)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.5)
    return module.eval()


def _torch_mha(ours: MultiHeadAttention) -> torch.nn.MultiheadAttention:
    """torch's MultiheadAttention holding our weights: in_proj = [W_q; W_k; W_v] (ours: q, then kv = [W_k; W_v])."""
    hidden = ours.q.in_features
    ref = torch.nn.MultiheadAttention(hidden, ours.heads, batch_first=True).eval()
    with torch.no_grad():
        ref.in_proj_weight.copy_(torch.cat([ours.q.weight, ours.kv.weight]))
        ref.in_proj_bias.copy_(torch.cat([ours.q.bias, ours.kv.bias]))
        ref.out_proj.weight.copy_(ours.out.weight)
        ref.out_proj.bias.copy_(ours.out.bias)
    return ref


def _formula(m: MultiHeadAttention, query, context, bias=None):
    """The maths written out: per head softmax(q k^T / sqrt(d) + bias) v, heads concatenated, W_o."""
    b, nq, _ = query.shape
    d = m.head_dim
    wk, wv = m.kv.weight[: m.heads * d], m.kv.weight[m.heads * d :]
    bk, bv = m.kv.bias[: m.heads * d], m.kv.bias[m.heads * d :]
    q = (query @ m.q.weight.T + m.q.bias).view(b, nq, m.heads, d)
    k = (context @ wk.T + bk).view(b, -1, m.heads, d)
    v = (context @ wv.T + bv).view(b, -1, m.heads, d)
    logits = torch.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(d)
    if bias is not None:
        logits = logits + bias
    probs = logits.softmax(-1)
    out = torch.einsum("bhqk,bkhd->bqhd", probs, v).reshape(b, nq, m.heads * d)
    return out @ m.out.weight.T + m.out.bias, probs


def _data(B=3, Q=4, K=6, seed=1):
    g = torch.Generator().manual_seed(seed)
    query, context = torch.randn(B, Q, H, generator=g), torch.randn(B, K, H, generator=g)
    mask = torch.ones(B, K, dtype=torch.bool)
    mask[1, 4:] = False  # item 1: two padded keys
    mask[2, 1] = False  # item 2: a masked key inside
    return query, context, mask


def test_cross_attention_matches_torch_multihead_attention_and_the_formula():
    m = _randomized(MultiHeadAttention(H, HEADS), 0)
    ref = _torch_mha(m)
    query, context, mask = _data()
    got = m(query, context, bias=additive_mask(mask))
    want, weights = ref(query, context, context, key_padding_mask=~mask, average_attn_weights=False)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    formula, probs = _formula(m, query, context, additive_mask(mask))
    torch.testing.assert_close(got, formula, rtol=1e-5, atol=1e-5)
    keys, _ = m.project_kv(context)
    scores = m.scores(query, keys, additive_mask(mask))  # the probabilities the figures read
    torch.testing.assert_close(scores, weights, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(scores, probs, rtol=1e-5, atol=1e-6)
    assert torch.all(scores[1, :, :, 4:] == 0) and torch.all(scores[2, :, :, 1] == 0)


def test_self_attention_and_precomputed_keys_match_torch():
    """``context=None`` attends over the query itself; ``kv=project_kv(context)`` (the text keys cached
    once per episode) gives the same as passing the context."""
    m = _randomized(MultiHeadAttention(H, HEADS), 2)
    ref = _torch_mha(m)
    query, context, mask = _data(K=4)
    want, _ = ref(query, query, query, key_padding_mask=~mask[:, :4])
    torch.testing.assert_close(m(query, bias=additive_mask(mask[:, :4])), want, rtol=1e-5, atol=1e-5)
    bias = additive_mask(mask)
    torch.testing.assert_close(m(query, kv=m.project_kv(context), bias=bias), m(query, context, bias=bias))


def test_a_per_head_logit_bias_is_torchs_float_attention_mask():
    """GASA's distance term enters as a float bias per head, [B, h, Q, K]: torch's attn_mask [B*h, Q, K]."""
    m = _randomized(MultiHeadAttention(H, HEADS), 3)
    ref = _torch_mha(m)
    query, context, mask = _data()
    g = torch.Generator().manual_seed(4)
    per_head = torch.randn(3, HEADS, 4, 6, generator=g)
    bias = per_head + additive_mask(mask)
    want, _ = ref(query, context, context, attn_mask=bias.reshape(3 * HEADS, 4, 6))
    torch.testing.assert_close(m(query, context, bias=bias), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shared", [True, False])
def test_gasa_is_self_attention_with_the_distance_term_in_the_logits(shared):
    """GASA(V) = softmax(V W_q (V W_k)^T / sqrt(d) + w D + b) V W_v (ATD Eq. 9), checked against torch."""
    gasa = _randomized(GASA(H, HEADS), 5)
    dist = _randomized(DistanceBias(2, HEADS, shared=shared), 6)
    g = torch.Generator().manual_seed(7)
    nodes = torch.randn(2, 5, H, generator=g)
    d = torch.rand(2, 5, 5, generator=g) * 10
    node_mask = torch.tensor([[True] * 5, [True, True, True, False, False]])
    graph_bias = dist(d, layer=1)
    w, b = (dist.weight[0], dist.bias[0]) if shared else (dist.weight[1], dist.bias[1])
    torch.testing.assert_close(graph_bias, d[:, None] * w[None, :, None, None] + b[None, :, None, None])
    bias = (additive_mask(node_mask) + graph_bias).expand(2, HEADS, 5, 5)
    want, _ = _torch_mha(gasa.attn)(nodes, nodes, nodes, attn_mask=bias.reshape(2 * HEADS, 5, 5))
    torch.testing.assert_close(gasa(nodes, additive_mask(node_mask), graph_bias), want, rtol=1e-5, atol=1e-5)
    probs = gasa.attention(nodes, additive_mask(node_mask), graph_bias)
    torch.testing.assert_close(probs, _formula(gasa.attn, nodes, nodes, bias)[1], rtol=1e-5, atol=1e-6)
    # the distance term changes the attention (w, b random): not dropped on the way
    assert not torch.allclose(probs, gasa.attention(nodes, additive_mask(node_mask)))


def _tokens(B=2, Ms=5, Mi=4, D=8, seed=8):
    g = torch.Generator().manual_seed(seed)
    smask = torch.ones(B, Ms, dtype=torch.bool)
    smask[1, 3:] = False
    imask = torch.ones(B, Mi, dtype=torch.bool)
    imask[0, 2:] = False
    return BrainTokens(torch.randn(B, Ms, D, generator=g), smask, torch.randn(B, Mi, D, generator=g), imask)


@pytest.mark.parametrize("mode", ["state", "imagination", "both"])
def test_mca_is_node_emb_plus_torch_attention_over_the_brain_tokens(mode):
    """V_fusion = V + MCA(LN(V), T) (Eq. 8): the node embeddings query the brain tokens T (a brain's
    projected states, or SGCA's output over both) with their mask, through torch's attention."""
    inj = _randomized(ATDInjection(mode, 8, H, HEADS, sgca_layers=2), 9)
    tokens = _tokens()
    node_emb = torch.randn(2, 3, H, generator=torch.Generator().manual_seed(10))
    if mode == "state":
        kv, mask = inj.state_in(tokens.state), tokens.state_mask
    elif mode == "imagination":
        kv, mask = inj.imagine_in(tokens.imagine), tokens.imagine_mask
    else:  # SGCA left_to_right: the state queries the imagination; T is its output, on the state's mask
        kv, mask, _ = inj.sgca(
            inj.state_in(tokens.state), inj.imagine_in(tokens.imagine), tokens.state_mask, tokens.imagine_mask
        )
        assert torch.equal(mask, tokens.state_mask)
    attended, _ = _torch_mha(inj.mca)(inj.norm_q(node_emb), kv, kv, key_padding_mask=~mask)
    torch.testing.assert_close(inj(node_emb, tokens), node_emb + attended, rtol=1e-5, atol=1e-5)
    # the masked tokens take no part: moving them changes nothing
    moved = BrainTokens(
        tokens.state.masked_fill(~tokens.state_mask[..., None], 40.0),
        tokens.state_mask,
        tokens.imagine.masked_fill(~tokens.imagine_mask[..., None], -40.0),
        tokens.imagine_mask,
    )
    torch.testing.assert_close(inj(node_emb, moved), inj(node_emb, tokens), rtol=1e-5, atol=1e-5)
