"""State-Grounded Cross-Attention (SGCA, paper Sec. 3.2 "State Grounded Imagination", Eq. 5-7).

The left brain's state embedding grounds the right brain's imagination:

    Q = State_E W_q,  K = Imagine_E W_k,  V = Imagine_E W_v
    A = softmax(cos(Q, K) / tau)          (tau learnable, one per layer)
    SGCA(State_E, Imagine_E) = A V

Stacked 1-4 layers (Table 5): layer l+1 uses the output of layer l as its query, with a residual and
LayerNorm. Variants (supplementary Table 2):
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

from ..policy_config import SGCA_VARIANTS as VARIANTS


class CosineCrossAttentionLayer(nn.Module):
    """One SGCA layer: cosine-similarity attention with a learnable temperature.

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
        q = F.normalize(self.w_q(query), dim=-1)
        k = F.normalize(self.w_k(kv), dim=-1)
        logits = q @ k.transpose(1, 2) / self.tau  # [B, Nq, Mkv], cosine / tau
        if kv_mask is not None:
            logits = logits.masked_fill(~kv_mask[:, None, :], torch.finfo(logits.dtype).min)
        attn = logits.softmax(dim=-1)
        out = attn @ self.w_v(kv)
        return self.norm(query + out), attn


class SGCA(nn.Module):
    """Stack of ``num_layers`` cosine cross-attention layers grounding imagination on the state.

    forward(state [B, Ns, D], imagine [B, Mi, D], state_mask [B, Ns], imagine_mask [B, Mi])
      -> (tokens [B, T, D], mask [B, T], attentions: list of [B, Nq, Mkv] per layer)
    """

    def __init__(self, dim: int, num_layers: int = 1, variant: str = "left_to_right", init_tau: float = 0.1):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"unknown SGCA variant {variant!r} (choose from {', '.join(VARIANTS)})")
        if not 1 <= num_layers <= 4 and variant != "parallel":
            raise ValueError(f"SGCA num_layers must be 1-4, got {num_layers}")
        self.variant = variant
        self.layers = (
            nn.ModuleList()
            if variant == "parallel"
            else nn.ModuleList(CosineCrossAttentionLayer(dim, init_tau) for _ in range(num_layers))
        )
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
