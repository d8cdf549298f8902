"""ATD's injection of the brains into the graph policy (paper Sec. 3.2, Eq. 5-8): SGCA, then MCA.

Per decision step, the two frozen brains give their LM-encoder states (served by
:class:`~textdreamer.agents.brain_source.BrainSource`): State E_t [B, Ms, d_lm] and Imagine E_t
[B, Mi, d_lm]. :class:`ATDInjection` (a :class:`~textdreamer.policy.model.NodeFusion`):

    (optional, ``policy.brain_tokens`` = P > 0: each brain's valid states mean-pooled into P contiguous
     segments, [B, m, d_lm] -> [B, P, d_lm]; the cost of the steps below scales with the token count)
    S = LN(W_s State E_t),  I = LN(W_i Imagine E_t)                  [B, Ms|Mi, H]
    T = SGCA(S, I)            (policy.brains = both; S or I alone for state / imagination)
    V_fusion = V + Drop(MCA(LN(V), T))                                 (Eq. 8; V = [STOP] + node tokens)

MCA's output projection starts at zero (:meth:`ATDInjection.start_as_identity`, called by
:class:`~textdreamer.policy.model.GraphPolicy` after its initialisation), so an untrained injection is the
identity: ATD starts as the baseline (exactly, when it fine-tunes one) and the brains' tokens enter as
the gradients find them useful, instead of as a random perturbation of every node (zero-initialised
residual branches: ControlNet's zero convolutions, LoRA's B = 0; the paper does not state MCA's init).

``policy.brains`` switches the rows of Table 4: ``none`` (no injection: the baseline), ``state``,
``imagination``, ``both`` (SGCA). ``policy.sgca_variant`` picks supplementary Table 2's structure,
``policy.sgca_layers`` Table 5's depth and ``policy.sgca_form`` the layer (``paper`` Eq. 6-8 or
``residual_ln``, see SGCA below).

This module follows the data flow: :class:`BrainTokens` (the brains' states of one step;
:func:`~textdreamer.brains.cache.pool_tokens` averages them into segments), SGCA (:func:`cosine_attention`, its two layer forms, :class:`SGCA`), then
:class:`ATDInjection` (projections, SGCA, MCA) and :func:`make_injection` (from ``policy.*``).

State-Grounded Cross-Attention (SGCA, paper Sec. 3.2 "State Grounded Imagination", Eq. 6-8).

The left brain's state embedding grounds the right brain's imagination. ``policy.sgca_form``:

* ``residual_ln`` (default, :class:`CosineCrossAttentionLayer`): ``A = softmax(cos(Q, K) / tau)`` with a
  learnable tau per layer and output ``LN(query + A V)``; runs stored before ``sgca_form`` existed used it.

* ``paper``, the paper's equations as written (:class:`PaperCrossAttentionLayer`)::

      Q = State_E W_q,  K = Imagine_E W_k,  V = Imagine_E W_v        (no biases)
      A = softmax(cos(Q, K))                                          (no temperature)
      SGCA(State_E, Imagine_E) = A V                                  (no residual, no LayerNorm)

  Cosines lie in [-1, 1], so over M keys the best key gets at most e^2 ~ 7x the weight of the worst:
  each row of A is close to uniform and the output close to the mean of V, whatever the state; without a
  residual the state itself does not reach the output. On SYN this form does not carry even the true
  label texts (the brains table's oracle row), the residual_ln form does.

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
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..brains.cache import pool_tokens
from ..policy_config import SGCA_FORMS as FORMS
from ..policy_config import SGCA_VARIANTS as VARIANTS
from .model import MultiHeadAttention, additive_mask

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


# ---- SGCA (Eq. 6-8) ------------------------------------------------------------------------------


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
        self,
        dim: int,
        num_layers: int = 1,
        variant: str = "left_to_right",
        init_tau: float = 0.1,
        form: str = "residual_ln",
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


# ---- SGCA + MCA: the injection (Eq. 8) -----------------------------------------------------------


class ATDInjection(nn.Module):
    """SGCA + MCA: fuse the graph's node embeddings with the brains' states.

    Args:
        mode: ``state``, ``imagination`` or ``both``.
        brain_dim: d_lm, width of the brains' encoder states.
        hidden: H, the policy width; heads: MCA heads.
        sgca_layers, sgca_variant, sgca_tau, sgca_form: SGCA depth, structure, initial temperature
            (``residual_ln`` only) and layer form (``both``).
        dropout: on the MCA residual branch.
        brain_dropout: in training, the share of items (per step) whose MCA branch is left out (a
            regulariser: the policy also learns to decide without the brains).
        brain_tokens: P > 0 mean-pools each brain's states into P segments first (:func:`pool_tokens`).
    ``forward(node_emb [B, S, H], tokens: BrainTokens, mask=None)`` -> [B, S, H]. With ``record = True``
    the last call's SGCA attention maps are kept in ``last_attentions`` (list per layer of [B, Nq, Mkv])
    and SGCA's inputs in ``last_sgca_inputs`` (state [B, Ns, H], imagine [B, Mi, H] and their masks), which
    ``sgca`` can be called on recombined (another step's state on these keys).
    """

    def __init__(
        self,
        mode: str,
        brain_dim: int,
        hidden: int,
        heads: int,
        sgca_layers: int = 1,
        sgca_variant: str = "left_to_right",
        sgca_tau: float = 0.1,
        dropout: float = 0.0,
        brain_tokens: int = 0,
        sgca_form: str = "residual_ln",
        brain_dropout: float = 0.0,
    ):
        super().__init__()
        if brain_tokens < 0:
            raise ValueError(f"policy.brain_tokens must be >= 0, got {brain_tokens}")
        self.brain_dropout = brain_dropout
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
        self.last_sgca_inputs: tuple[torch.Tensor, ...] = ()

    def start_as_identity(self) -> None:
        """Zero MCA's output projection: ``forward`` then returns ``node_emb`` unchanged until it trains."""
        with torch.no_grad():
            self.mca.out.weight.zero_()
            self.mca.out.bias.zero_()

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
        inputs = (self.state_in(tokens.state), self.imagine_in(tokens.imagine), tokens.state_mask, tokens.imagine_mask)
        out, mask, attentions = self.sgca(*inputs)
        if self.record:
            self.last_attentions = [a.detach() for a in attentions]
            self.last_sgca_inputs = tuple(x.detach() if x is not None else None for x in inputs)
        return out, mask

    def forward(self, node_emb: torch.Tensor, tokens: BrainTokens, mask: torch.Tensor | None = None) -> torch.Tensor:
        kv_tokens, kv_mask = self.fused_tokens(tokens)
        fused = self.mca(self.norm_q(node_emb), context=kv_tokens, bias=additive_mask(kv_mask, node_emb.dtype))
        if self.training and self.brain_dropout > 0:  # the brains left out for a share of the items
            keep = torch.rand(fused.shape[0], device=fused.device) >= self.brain_dropout
            fused = fused * keep[:, None, None].to(fused.dtype)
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
        cfg.brain_dropout,
    )
