"""State-Grounded Cross-Attention (SGCA, paper Sec. 3.2 "State Grounded Imagination", Eq. 6-8).

The left brain's state embedding grounds the right brain's imagination. ``policy.sgca_form``:

* ``paper`` (default), the paper's equations as written (:class:`PaperCrossAttentionLayer`)::

      Q = State_E W_q,  K = Imagine_E W_k,  V = Imagine_E W_v        (no biases)
      A = softmax(cos(Q, K))                                          (no temperature)
      SGCA(State_E, Imagine_E) = A V                                  (no residual, no LayerNorm)

* ``residual_ln`` (the form of runs before ``sgca_form`` existed, :class:`CosineCrossAttentionLayer`):
  ``A = softmax(cos(Q, K) / tau)`` with a learnable tau per layer and output ``LN(query + A V)``.

Stacked 1-4 layers (Table 5): layer l+1 takes layer l's output as its query, the key/value stay the
same tokens. Structures (supplementary Table 2, ``policy.sgca_variant``):
  * ``left_to_right`` (default): state is the query, imagination the key/value.
  * ``right_to_left``: roles swapped (imagination queries the state).
  * ``parallel``: no SGCA; state and imagination are summed: each (projected) state token gets the
    masked mean of the (projected) imagination tokens added, so the imagination reaches the policy
    unfiltered (uniform weights instead of state-grounded attention). Output has the state's shape.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..policy_config import SGCA_FORMS as FORMS
from ..policy_config import SGCA_VARIANTS as VARIANTS


def cosine_attention(q: torch.Tensor, k: torch.Tensor, kv_mask: torch.Tensor | None, tau=None) -> torch.Tensor:
    """softmax(cos(q, k) [/ tau]) over the real keys: q [B, Nq, D], k [B, Mkv, D], kv_mask [B, Mkv] -> [B, Nq, Mkv]."""
    logits = F.normalize(q, dim=-1) @ F.normalize(k, dim=-1).transpose(1, 2)
    if tau is not None:
        logits = logits / tau
    if kv_mask is not None:
        logits = logits.masked_fill(~kv_mask[:, None, :], torch.finfo(logits.dtype).min)
    return logits.softmax(dim=-1)


class PaperCrossAttentionLayer(nn.Module):
    """One SGCA layer as the paper writes it: ``A = softmax(cos(Q W_q, K W_k))``, output ``A (V W_v)``.

    ``forward(query [B, Nq, D], kv [B, Mkv, D], kv_mask [B, Mkv] (True = real token))`` ->
    (out [B, Nq, D], A [B, Nq, Mkv]; each row sums to 1 over the real tokens).
    """

    def __init__(self, dim: int):
        super().__init__()
        self.w_q = nn.Linear(dim, dim, bias=False)
        self.w_k = nn.Linear(dim, dim, bias=False)
        self.w_v = nn.Linear(dim, dim, bias=False)

    def forward(self, query: torch.Tensor, kv: torch.Tensor, kv_mask: torch.Tensor | None = None):
        attn = cosine_attention(self.w_q(query), self.w_k(kv), kv_mask)
        return attn @ self.w_v(kv), attn


class CosineCrossAttentionLayer(nn.Module):
    """One ``residual_ln`` SGCA layer: cosine attention with a learnable temperature, ``LN(query + A V)``.

    Args:
        dim: width of query and key/value tokens (both already in the policy's width).
        init_tau: initial temperature; the logits are cos / tau, tau = exp(log_tau) > 0.
    """

    def __init__(self, dim: int, init_tau: float = 0.1):
        super().__init__()
        self.w_q = nn.Linear(dim, dim)
        self.w_k = nn.Linear(dim, dim)
        self.w_v = nn.Linear(dim, dim)
        self.log_tau = nn.Parameter(torch.tensor(math.log(init_tau)))
        self.norm = nn.LayerNorm(dim)

    @property
    def tau(self) -> torch.Tensor:
        return self.log_tau.exp()

    def forward(self, query: torch.Tensor, kv: torch.Tensor, kv_mask: torch.Tensor | None = None):
        """query [B, Nq, D], kv [B, Mkv, D], kv_mask [B, Mkv] (True = real token).

        Returns (out [B, Nq, D], attention A [B, Nq, Mkv]; each row sums to 1 over real tokens).
        """
        attn = cosine_attention(self.w_q(query), self.w_k(kv), kv_mask, self.tau)
        out = attn @ self.w_v(kv)
        return self.norm(query + out), attn


class SGCA(nn.Module):
    """Stack of ``num_layers`` cosine cross-attention layers grounding imagination on the state.

    forward(state [B, Ns, D], imagine [B, Mi, D], state_mask [B, Ns], imagine_mask [B, Mi])
      -> (tokens [B, T, D], mask [B, T], attentions: list of [B, Nq, Mkv] per layer)
    """

    def __init__(
        self, dim: int, num_layers: int = 4, variant: str = "left_to_right", init_tau: float = 0.1, form: str = "paper"
    ):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown SGCA variant {variant!r} (choose from {', '.join(VARIANTS)})")
        if form not in FORMS:
            raise ValueError(f"unknown SGCA form {form!r} (choose from {', '.join(FORMS)})")
        if not 1 <= num_layers <= 4 and variant != "parallel":
            raise ValueError(f"SGCA num_layers must be 1-4, got {num_layers}")
        self.variant, self.form = variant, form

        def layer():
            return PaperCrossAttentionLayer(dim) if form == "paper" else CosineCrossAttentionLayer(dim, init_tau)

        self.layers = nn.ModuleList() if variant == "parallel" else nn.ModuleList(layer() for _ in range(num_layers))
        self.state_proj = nn.Linear(dim, dim) if variant == "parallel" else None
        self.imagine_proj = nn.Linear(dim, dim) if variant == "parallel" else None

    def forward(self, state, imagine, state_mask=None, imagine_mask=None):
        B = state.shape[0]
        if state_mask is None:
            state_mask = torch.ones(state.shape[:2], dtype=torch.bool, device=state.device)
        if imagine_mask is None:
            imagine_mask = torch.ones(imagine.shape[:2], dtype=torch.bool, device=imagine.device)
        if self.variant == "parallel":
            w = imagine_mask.to(imagine.dtype)[..., None]  # [B, Mi, 1]
            pooled = (self.imagine_proj(imagine) * w).sum(1, keepdim=True) / w.sum(1, keepdim=True).clamp(min=1)
            return self.state_proj(state) + pooled, state_mask, []
        if self.variant == "left_to_right":
            query, q_mask, kv, kv_mask = state, state_mask, imagine, imagine_mask
        else:
            query, q_mask, kv, kv_mask = imagine, imagine_mask, state, state_mask
        attentions = []
        x = query
        for layer in self.layers:
            x, attn = layer(x, kv, kv_mask)
            attentions.append(attn)
        assert x.shape[0] == B
        return x, q_mask, attentions
