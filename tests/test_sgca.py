"""SGCA: cosine attention rows sum to 1, tau is learnable, variants' shapes and roles."""

import pytest
import torch

from textdreamer.policy.sgca import SGCA


def _inputs(B=2, Ns=5, Mi=7, D=16):
    g = torch.Generator().manual_seed(0)
    state, imagine = torch.randn(B, Ns, D, generator=g), torch.randn(B, Mi, D, generator=g)
    imask = torch.ones(B, Mi, dtype=torch.bool)
    if B > 1:
        imask[1, 4:] = False
    return state, imagine, torch.ones(B, Ns, dtype=torch.bool), imask


@pytest.mark.parametrize("layers", [1, 2, 3, 4])
def test_rows_sum_to_one_and_masked(layers):
    state, imagine, smask, imask = _inputs()
    out, mask, attns = SGCA(16, layers)(state, imagine, smask, imask)
    assert out.shape == state.shape and mask.shape == smask.shape and len(attns) == layers
    for a in attns:
        assert a.shape == (2, 5, 7)
        torch.testing.assert_close(a.sum(-1), torch.ones(2, 5))
        assert torch.all(a[1, :, 4:] == 0)


def test_attention_is_cosine_over_tau():
    state, imagine, *_ = _inputs(B=1)
    layer = SGCA(16, 1).layers[0]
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
    m = SGCA(16, 2)
    out, _, _ = m(state, imagine)
    out.pow(2).sum().backward()
    for layer in m.layers:
        assert layer.log_tau.requires_grad and layer.log_tau.grad is not None and layer.log_tau.grad != 0


def test_variants_roles():
    state, imagine, smask, imask = _inputs()
    out, mask, attns = SGCA(16, 2, "right_to_left")(state, imagine, smask, imask)
    assert out.shape == imagine.shape and attns[0].shape == (2, 7, 5)  # imagination queries the state
    torch.testing.assert_close(mask, imask)
    out, mask, attns = SGCA(16, 1, "parallel")(state, imagine, smask, imask)
    assert out.shape == state.shape and attns == [] and torch.equal(mask, smask)
    m = SGCA(16, 1, "parallel")
    a, _, _ = m(state, imagine, smask, imask)
    b, _, _ = m(state, imagine.flip(1), smask, imask)
    torch.testing.assert_close(a[0], b[0])  # item 0 (no padding) is order-free: a uniform, unfiltered sum
    with pytest.raises(ValueError):
        SGCA(16, 1, "sideways")
