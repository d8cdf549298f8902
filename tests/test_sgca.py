"""SGCA: the paper form (Eq. 6-8) on hand-computed cases and masks, the residual_ln variant as before
(cosine / tau, LN(query + A V), learnable tau), the structures' shapes and roles."""

import math

import pytest
import torch

from textdreamer.policy.atd import SGCA, CosineCrossAttentionLayer, PaperCrossAttentionLayer


def _inputs(B=2, Ns=5, Mi=7, D=16):
    g = torch.Generator().manual_seed(0)
    state, imagine = torch.randn(B, Ns, D, generator=g), torch.randn(B, Mi, D, generator=g)
    imask = torch.ones(B, Mi, dtype=torch.bool)
    if B > 1:
        imask[1, 4:] = False
    return state, imagine, torch.ones(B, Ns, dtype=torch.bool), imask


def _set_identity(model: SGCA, v_scale: float = 1.0):
    with torch.no_grad():
        for layer in model.layers:
            layer.w_q.weight.copy_(torch.eye(2))
            layer.w_k.weight.copy_(torch.eye(2))
            layer.w_v.weight.copy_(v_scale * torch.eye(2))


def _plain_sgca(q, keys, values):
    """softmax over cos(q, k_i) and sum_i a_i v_i, in plain Python (lists of floats)."""
    norm = math.hypot(*q)
    cos = [(q[0] * k[0] + q[1] * k[1]) / (norm * math.hypot(*k)) for k in keys]
    e = [math.exp(c) for c in cos]
    a = [x / sum(e) for x in e]
    return [sum(a[i] * values[i][d] for i in range(len(a))) for d in (0, 1)], a


def test_paper_form_one_layer_by_hand():
    m = SGCA(2, 1, form="paper")
    assert isinstance(m.layers[0], PaperCrossAttentionLayer)
    _set_identity(m, v_scale=2.0)
    state = torch.tensor([[[1.0, 0.0]]])  # one query
    imagine = torch.tensor([[[3.0, 0.0], [0.0, 0.5], [-2.0, 0.0]]])  # cos with the query: 1, 0, -1
    out, mask, (attn,) = m(state, imagine)
    z = math.e + 1 + 1 / math.e
    a = [math.e / z, 1 / z, (1 / math.e) / z]
    expected = [2 * (3.0 * a[0] + 0.0 * a[1] - 2.0 * a[2]), 2 * (0.5 * a[1])]  # A (V W_v), W_v = 2 I
    torch.testing.assert_close(attn, torch.tensor([[a]]))
    torch.testing.assert_close(out, torch.tensor([[expected]]))  # no residual, no LayerNorm
    assert mask.tolist() == [[True]]


def test_paper_form_stacked_layers_feed_the_output_back_as_query():
    m = SGCA(2, 3, form="paper")
    _set_identity(m)
    q0 = [1.0, 1.0]
    keys = [[1.0, 0.0], [0.0, 2.0], [-1.0, -3.0]]
    out, _, attns = m(torch.tensor([[q0]]), torch.tensor([keys]))
    q, a_by_layer = q0, []
    for _ in range(3):
        q, a = _plain_sgca(q, keys, keys)  # layer l+1's query is layer l's output; K = V = imagination
        a_by_layer.append(a)
    torch.testing.assert_close(out, torch.tensor([[q]]))
    for got, want in zip(attns, a_by_layer, strict=True):
        torch.testing.assert_close(got, torch.tensor([[want]]))


def test_paper_form_masks_padded_keys():
    m = SGCA(2, 2, form="paper")
    _set_identity(m)
    keys = [[1.0, 0.0], [0.0, 2.0], [-1.0, -3.0]]
    mask = torch.tensor([[True, True, False]])
    out, _, attns = m(torch.tensor([[[1.0, 1.0]]]), torch.tensor([keys]), imagine_mask=mask)
    q = [1.0, 1.0]
    for _ in range(2):
        q, _ = _plain_sgca(q, keys[:2], keys[:2])  # the padded key takes no part
    torch.testing.assert_close(out, torch.tensor([[q]]))
    assert all(a[0, 0, 2] == 0 for a in attns)
    moved = torch.tensor([keys]).clone()
    moved[0, 2] = torch.tensor([50.0, -7.0])
    out2, _, _ = m(torch.tensor([[[1.0, 1.0]]]), moved, imagine_mask=mask)
    torch.testing.assert_close(out, out2, rtol=0, atol=0)


def test_paper_form_has_no_temperature_norm_or_bias():
    names = set(dict(SGCA(16, 2, form="paper").named_parameters()))
    assert names == {f"layers.{i}.w_{p}.weight" for i in (0, 1) for p in "qkv"}


@pytest.mark.parametrize("form", ["paper", "residual_ln"])
@pytest.mark.parametrize("layers", [1, 2, 3, 4])
def test_rows_sum_to_one_and_masked(layers, form):
    state, imagine, smask, imask = _inputs()
    out, mask, attns = SGCA(16, layers, form=form)(state, imagine, smask, imask)
    assert out.shape == state.shape and mask.shape == smask.shape and len(attns) == layers
    for a in attns:
        assert a.shape == (2, 5, 7)
        torch.testing.assert_close(a.sum(-1), torch.ones(2, 5))
        assert torch.all(a[1, :, 4:] == 0)


class _LayerBeforeForms(torch.nn.Module):
    """CosineCrossAttentionLayer as it was before ``policy.sgca_form`` (frozen copy, the reference)."""

    def __init__(self, dim, init_tau=0.1):
        super().__init__()
        self.w_q, self.w_k, self.w_v = (torch.nn.Linear(dim, dim) for _ in range(3))
        self.log_tau = torch.nn.Parameter(torch.tensor(math.log(init_tau)))
        self.norm = torch.nn.LayerNorm(dim)

    def forward(self, query, kv, kv_mask=None):
        q = torch.nn.functional.normalize(self.w_q(query), dim=-1)
        k = torch.nn.functional.normalize(self.w_k(kv), dim=-1)
        logits = q @ k.transpose(1, 2) / self.log_tau.exp()
        if kv_mask is not None:
            logits = logits.masked_fill(~kv_mask[:, None, :], torch.finfo(logits.dtype).min)
        attn = logits.softmax(dim=-1)
        return self.norm(query + attn @ self.w_v(kv)), attn


def test_residual_ln_variant_is_unchanged():
    state, imagine, smask, imask = _inputs()
    torch.manual_seed(3)
    old = torch.nn.ModuleList(_LayerBeforeForms(16) for _ in range(2))
    torch.manual_seed(3)
    new = SGCA(16, 2, form="residual_ln")
    assert all(isinstance(layer, CosineCrossAttentionLayer) for layer in new.layers)
    old_sd, new_sd = old.state_dict(), new.layers.state_dict()
    assert list(old_sd) == list(new_sd) and all(torch.equal(old_sd[k], new_sd[k]) for k in old_sd)
    x, want = state, []
    for layer in old:
        x, a = layer(x, imagine, imask)
        want.append(a)
    out, _, attns = new(state, imagine, smask, imask)
    assert torch.equal(out, x) and all(torch.equal(a, b) for a, b in zip(attns, want, strict=True))


def test_attention_is_cosine_over_tau():
    state, imagine, *_ = _inputs(B=1)
    layer = SGCA(16, 1, form="residual_ln").layers[0]
    _, attn = layer(state, imagine)
    q = torch.nn.functional.normalize(layer.w_q(state), dim=-1)
    k = torch.nn.functional.normalize(layer.w_k(imagine), dim=-1)
    torch.testing.assert_close(attn, (q @ k.transpose(1, 2) / layer.tau).softmax(-1))
    # scaling the key input does not change cosine attention when the key projection has no bias
    with torch.no_grad():
        layer.w_k.bias.zero_()
    _, a1 = layer(state, imagine)
    _, a2 = layer(state, imagine * 3.0)
    torch.testing.assert_close(a1, a2)


def test_tau_is_learnable():
    state, imagine, *_ = _inputs()
    m = SGCA(16, 2, form="residual_ln")
    out, _, _ = m(state, imagine)
    out.pow(2).sum().backward()
    for layer in m.layers:
        assert layer.log_tau.requires_grad and layer.log_tau.grad is not None and layer.log_tau.grad != 0


@pytest.mark.parametrize("form", ["paper", "residual_ln"])
def test_variants_roles(form):
    state, imagine, smask, imask = _inputs()
    out, mask, attns = SGCA(16, 2, "right_to_left", form=form)(state, imagine, smask, imask)
    assert out.shape == imagine.shape and attns[0].shape == (2, 7, 5)  # imagination queries the state
    torch.testing.assert_close(mask, imask)
    out, mask, attns = SGCA(16, 1, "parallel", form=form)(state, imagine, smask, imask)
    assert out.shape == state.shape and attns == [] and torch.equal(mask, smask)
    m = SGCA(16, 1, "parallel")
    a, _, _ = m(state, imagine, smask, imask)
    b, _, _ = m(state, imagine.flip(1), smask, imask)
    torch.testing.assert_close(a[0], b[0])  # item 0 (no padding) is order-free: a uniform, unfiltered sum
    with pytest.raises(ValueError, match="unknown SGCA variant 'sideways'"):
        SGCA(16, 1, "sideways")
    with pytest.raises(ValueError, match="unknown SGCA form 'layernorm'"):
        SGCA(16, 1, form="layernorm")


# distinct, non-symmetric projections: swapping any two of W_q, W_k, W_v changes the result
W_Q = [[1.0, 2.0], [0.0, 1.0]]
W_K = [[0.0, 1.0], [-1.0, 0.5]]
W_V = [[2.0, 0.0], [1.0, -1.0]]


def _matvec(w, x):
    return [w[0][0] * x[0] + w[0][1] * x[1], w[1][0] * x[0] + w[1][1] * x[1]]


def _by_hand(queries, keys, w_q, w_k, w_v, tau=1.0, mask=None):
    """Per query: a_i = softmax_i(cos(W_q q, W_k k_i) / tau) over the real keys, out = sum_i a_i W_v k_i."""
    real = [i for i in range(len(keys)) if mask is None or mask[i]]
    outs, attns = [], []
    for q in queries:
        qp = _matvec(w_q, q)
        cos = {}
        for i in real:
            kp = _matvec(w_k, keys[i])
            cos[i] = (qp[0] * kp[0] + qp[1] * kp[1]) / (math.hypot(*qp) * math.hypot(*kp))
        z = sum(math.exp(c / tau) for c in cos.values())
        a = [math.exp(cos[i] / tau) / z if i in cos else 0.0 for i in range(len(keys))]
        vs = [_matvec(w_v, k) for k in keys]
        outs.append([sum(a[i] * vs[i][d] for i in real) for d in (0, 1)])
        attns.append(a)
    return outs, attns


def _set(layer, w_q, w_k, w_v):
    with torch.no_grad():
        for lin, w in ((layer.w_q, w_q), (layer.w_k, w_k), (layer.w_v, w_v)):
            lin.weight.copy_(torch.tensor(w))
            if lin.bias is not None:
                lin.bias.zero_()


QUERIES = [[1.0, 0.0], [0.5, -1.0], [-1.0, 2.0]]  # three state tokens
KEYS = [[1.0, 1.0], [2.0, -1.0], [0.0, 1.5], [-1.0, -0.5]]  # four imagination tokens


def test_paper_form_distinct_projections_several_queries_by_hand():
    """W_q projects the queries (the state), W_k and W_v the keys (the imagination): the output and
    the attention of three queries over four keys (one of them padded) equal the hand computation,
    and would not with any two of the projections' roles swapped."""
    m = SGCA(2, 1, form="paper")
    _set(m.layers[0], W_Q, W_K, W_V)
    mask = [True, True, True, False]
    out, _, (attn,) = m(torch.tensor([QUERIES]), torch.tensor([KEYS]), imagine_mask=torch.tensor([mask]))
    want, want_a = _by_hand(QUERIES, KEYS, W_Q, W_K, W_V, mask=mask)
    torch.testing.assert_close(attn, torch.tensor([want_a]))
    torch.testing.assert_close(out, torch.tensor([want]))
    for swapped in ((W_K, W_Q, W_V), (W_Q, W_V, W_K), (W_V, W_K, W_Q)):
        other, other_a = _by_hand(QUERIES, KEYS, *swapped, mask=mask)
        assert not torch.allclose(out, torch.tensor([other]), atol=1e-3), swapped
    # the roles of the inputs too: right_to_left lets the imagination query the state
    r2l = SGCA(2, 1, "right_to_left", form="paper")
    _set(r2l.layers[0], W_Q, W_K, W_V)
    out, mask_out, (attn,) = r2l(torch.tensor([QUERIES]), torch.tensor([KEYS]))
    want, want_a = _by_hand(KEYS, QUERIES, W_Q, W_K, W_V)
    torch.testing.assert_close(out, torch.tensor([want]))
    torch.testing.assert_close(attn, torch.tensor([want_a]))
    assert attn.shape == (1, 4, 3) and mask_out.shape == (1, 4)


def test_residual_ln_distinct_projections_several_queries_by_hand():
    """residual_ln: LN(q + sum_i a_i W_v k_i) with a_i = softmax(cos(W_q q, W_k k_i) / tau), by hand."""
    layer = CosineCrossAttentionLayer(2, init_tau=0.5)
    _set(layer, W_Q, W_K, W_V)
    out, attn = layer(torch.tensor([QUERIES]), torch.tensor([KEYS]))
    want, want_a = _by_hand(QUERIES, KEYS, W_Q, W_K, W_V, tau=0.5)
    torch.testing.assert_close(attn, torch.tensor([want_a]))
    # LayerNorm of a 2-vector x: (x - mean) / sqrt(var + eps), then its (default 1, 0) affine
    eps, expect = layer.norm.eps, []
    for q, o in zip(QUERIES, want, strict=True):
        x = [q[0] + o[0], q[1] + o[1]]
        mean = (x[0] + x[1]) / 2
        var = ((x[0] - mean) ** 2 + (x[1] - mean) ** 2) / 2
        expect.append([(v - mean) / math.sqrt(var + eps) for v in x])
    torch.testing.assert_close(out, torch.tensor([expect]))
    _, swapped = _by_hand(QUERIES, KEYS, W_K, W_Q, W_V, tau=0.5)  # W_q and W_k swapped: other attention
    assert not torch.allclose(attn, torch.tensor([swapped]), atol=1e-3)
