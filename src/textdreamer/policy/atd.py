"""ATD's injection of the brains into the graph policy (paper Sec. 3.2, Eq. 5-8).

Per decision step, the two frozen brains give their LM-encoder states (served by
:class:`~textdreamer.agents.brain_source.BrainSource`): State E_t [B, Ms, d_lm] and Imagine E_t
[B, Mi, d_lm]. :class:`ATDInjection` (a :class:`~textdreamer.policy.layers.NodeFusion`):

    (optional, ``policy.brain_tokens`` = P > 0: each brain's valid states mean-pooled into P contiguous
     segments, [B, m, d_lm] -> [B, P, d_lm]; the cost of the steps below scales with the token count)
    S = LN(W_s State E_t),  I = LN(W_i Imagine E_t)                  [B, Ms|Mi, H]
    T = SGCA(S, I)            (policy.brains = both; S or I alone for state / imagination)
    V_fusion = V + Drop(MCA(LN(V), T))                                 (Eq. 8; V = [STOP] + node tokens)

``policy.brains`` switches the rows of Table 4: ``none`` (no injection: the baseline), ``state``,
``imagination``, ``both`` (SGCA). ``policy.sgca_variant`` picks supplementary Table 2's structure,
``policy.sgca_layers`` Table 5's depth and ``policy.sgca_form`` the layer (``paper`` Eq. 6-8 or
``residual_ln``, see :mod:`~textdreamer.policy.sgca`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .layers import MultiHeadAttention, additive_mask
from .sgca import SGCA

BRAIN_MODES = ("none", "state", "imagination", "both")


@dataclass
class BrainTokens:
    """The brains' encoder states for the active items of one step (None where a brain is off).

    Attributes:
        state: [B, Ms, d_lm] State E_t; state_mask [B, Ms] bool.
        imagine: [B, Mi, d_lm] Imagine E_t; imagine_mask [B, Mi] bool.
    """

    state: torch.Tensor | None = None
    state_mask: torch.Tensor | None = None
    imagine: torch.Tensor | None = None
    imagine_mask: torch.Tensor | None = None

    def to(self, device) -> BrainTokens:
        return BrainTokens(
            *(
                t.to(device) if t is not None else None
                for t in (self.state, self.state_mask, self.imagine, self.imagine_mask)
            )
        )


def pool_tokens(x: torch.Tensor, mask: torch.Tensor, segments: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of each of ``segments`` contiguous runs of the valid tokens (mask True, a prefix per row).

    x [B, M, D], mask [B, M] bool -> pooled [B, P, D], mask [B, P] (False for a segment with no token,
    when a row has fewer than P valid tokens). Token i of a row with L valid tokens goes to segment
    floor(i * P / L).
    """
    lengths = mask.sum(1, keepdim=True).clamp(min=1)  # [B, 1]
    pos = torch.arange(x.shape[1], device=x.device)[None, :]  # [1, M]
    seg = torch.div(pos * segments, lengths, rounding_mode="floor")  # [B, M]
    assign = (seg[:, None, :] == torch.arange(segments, device=x.device)[None, :, None]) & mask[:, None, :]
    weights = assign.to(x.dtype)  # [B, P, M]
    counts = weights.sum(-1, keepdim=True)  # [B, P, 1]
    return weights @ x / counts.clamp(min=1), counts[..., 0] > 0


class ATDInjection(nn.Module):
    """SGCA + MCA: fuse the graph's node embeddings with the brains' states.

    Args:
        mode: ``state``, ``imagination`` or ``both``.
        brain_dim: d_lm, width of the brains' encoder states.
        hidden: H, the policy width; heads: MCA heads.
        sgca_layers, sgca_variant, sgca_tau, sgca_form: SGCA depth, structure, initial temperature
            (``residual_ln`` only) and layer form (``both``).
        dropout: on the MCA residual branch.
        brain_tokens: P > 0 mean-pools each brain's states into P segments first (:func:`pool_tokens`).
    ``forward(node_emb [B, S, H], tokens: BrainTokens, mask=None)`` -> [B, S, H]. With ``record = True``
    the last call's SGCA attention maps are kept in ``last_attentions`` (list per layer of [B, Nq, Mkv]).
    """

    def __init__(
        self,
        mode: str,
        brain_dim: int,
        hidden: int,
        heads: int,
        sgca_layers: int = 4,
        sgca_variant: str = "left_to_right",
        sgca_tau: float = 0.1,
        dropout: float = 0.0,
        brain_tokens: int = 0,
        sgca_form: str = "paper",
    ):
        super().__init__()
        if brain_tokens < 0:
            raise ValueError(f"policy.brain_tokens must be >= 0, got {brain_tokens}")
        self.brain_tokens = brain_tokens
        if mode not in BRAIN_MODES[1:]:
            raise ValueError(f"ATD injection needs brains state, imagination or both, got {mode!r}")
        self.mode = mode
        uses_state, uses_imagine = mode in ("state", "both"), mode in ("imagination", "both")
        self.state_in = nn.Sequential(nn.Linear(brain_dim, hidden), nn.LayerNorm(hidden)) if uses_state else None
        self.imagine_in = nn.Sequential(nn.Linear(brain_dim, hidden), nn.LayerNorm(hidden)) if uses_imagine else None
        self.sgca = SGCA(hidden, sgca_layers, sgca_variant, sgca_tau, sgca_form) if mode == "both" else None
        self.norm_q = nn.LayerNorm(hidden)
        self.mca = MultiHeadAttention(hidden, heads)
        self.drop = nn.Dropout(dropout)
        self.record = False
        self.last_attentions: list[torch.Tensor] = []

    def fused_tokens(self, tokens: BrainTokens) -> tuple[torch.Tensor, torch.Tensor]:
        """The key/value tokens of MCA: T [B, M, H] and its mask [B, M] bool."""
        if self.brain_tokens:
            pooled = [
                pool_tokens(t, m, self.brain_tokens) if t is not None else (None, None)
                for t, m in ((tokens.state, tokens.state_mask), (tokens.imagine, tokens.imagine_mask))
            ]
            tokens = BrainTokens(*pooled[0], *pooled[1])
        if self.mode == "state":
            return self.state_in(tokens.state), tokens.state_mask
        if self.mode == "imagination":
            return self.imagine_in(tokens.imagine), tokens.imagine_mask
        out, mask, attentions = self.sgca(
            self.state_in(tokens.state), self.imagine_in(tokens.imagine), tokens.state_mask, tokens.imagine_mask
        )
        if self.record:
            self.last_attentions = [a.detach() for a in attentions]
        return out, mask

    def forward(self, node_emb: torch.Tensor, tokens: BrainTokens, mask: torch.Tensor | None = None) -> torch.Tensor:
        kv_tokens, kv_mask = self.fused_tokens(tokens)
        fused = self.mca(self.norm_q(node_emb), context=kv_tokens, bias=additive_mask(kv_mask, node_emb.dtype))
        return node_emb + self.drop(fused)


def make_injection(cfg, brain_dim: int | None) -> ATDInjection | None:
    """The injection ``policy.brains`` asks for (None for ``none``); ``cfg`` is a PolicyConfig."""
    if cfg.brains == "none":
        return None
    if not brain_dim:
        raise ValueError("policy.brains needs the brains' encoder width")
    return ATDInjection(
        cfg.brains,
        brain_dim,
        cfg.hidden_size,
        cfg.num_heads,
        cfg.sgca_layers,
        cfg.sgca_variant,
        cfg.sgca_tau,
        cfg.dropout,
        cfg.brain_tokens,
        cfg.sgca_form,
    )
