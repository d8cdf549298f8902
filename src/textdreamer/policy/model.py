"""GraphPolicy: DUET's global (topological-map) branch without pretraining (the ATD baseline).

References: DUET (Chen et al., CVPR 2022, ``GlocalTextPathNavCMT`` with ``fusion=global``) and ATD
Sec. 3.2 ("Graph-based Navigation Policy", Eq. 8-9). Per step:

1. ``encode_panorama``: view feature + angle + nav type -> 2-layer pre-LN transformer -> view tokens.
2. The rollout writes the step's panorama mean and candidate tokens to a slot bank and updates the
   :class:`~textdreamer.policy.graph_map.GraphMap`; ``gather_nodes`` averages each node's slots.
3. ``navigate``: node tokens = node image embedding + step embedding + position embedding (7-d);
   ``[STOP] + nodes`` -> optional ``injection`` (NodeFusion: ATD's MCA) -> L cross-modal graph
   layers (text cross-attention, GASA with ``w * D + b``, FFN) -> action head over STOP + unvisited
   nodes.

The instruction is encoded once per episode: ``prepare_text`` projects the frozen encoder's tokens
[B, L, D_txt] to H and caches each layer's keys/values (:class:`TextContext`).

Building blocks, first in this module (then :class:`GraphPolicy`): attention, GASA, the cross-modal
graph layer, the panorama encoder, the action head and the node-fusion extension point
(:class:`NodeFusion`, where :class:`~textdreamer.policy.atd.ATDInjection` plugs in). References: DUET
(Chen et al. 2022, ``vilmodel.py``: ``GraphLXRTXLayer``, ``GlobalMapEncoder``, ``ClsPrediction``) and
ATD Sec. 3.2 (Eq. 9, GASA). Shapes: B batch, S = 1 + N graph tokens ([STOP] + nodes), L text tokens,
P panorama tokens, H hidden, h heads.

All layers are pre-LN (LayerNorm before each residual branch), which trains from scratch without
warmup tricks; DUET's BERT layers are post-LN because they start from LXMERT weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import nn

from ..policy_config import PolicyConfig
from .graph_map import POS_DIM, GraphBatch

# ---- building blocks ------------------------------------------------------------------------------


def additive_mask(mask: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """[B, K] bool (True = attend) -> [B, 1, 1, K] additive mask (0 or -inf)."""
    out = torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill(~mask, float("-inf"))
    return out[:, None, None, :]


class MultiHeadAttention(nn.Module):
    """Scaled dot-product multi-head attention with an optional additive logit bias.

    ``forward(query [B, Q, H], context [B, K, H], bias [B, 1|h, Q|1, K] | None)`` -> [B, Q, H].
    The bias carries masks (-inf) and GASA's distance term; logits = q k^T / sqrt(d) + bias.
    """

    def __init__(self, hidden: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if hidden % heads:
            raise ValueError(f"hidden size {hidden} is not a multiple of {heads} heads")
        self.heads, self.head_dim = heads, hidden // heads
        self.q = nn.Linear(hidden, hidden)
        self.kv = nn.Linear(hidden, 2 * hidden)
        self.out = nn.Linear(hidden, hidden)
        self.dropout = dropout

    def project_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values [B, h, K, d] of ``context`` [B, K, H] (cacheable for a fixed context)."""
        b, k, _ = context.shape
        kv = self.kv(context).view(b, k, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return kv[0], kv[1]

    def scores(self, query: torch.Tensor, keys: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """Attention probabilities [B, h, Q, K] (rows with every key masked become 0)."""
        b, q, _ = query.shape
        qh = self.q(query).view(b, q, self.heads, self.head_dim).transpose(1, 2)
        logits = qh @ keys.transpose(-1, -2) / math.sqrt(self.head_dim)
        if bias is not None:
            logits = logits + bias
        return torch.softmax(logits, dim=-1).nan_to_num(0.0)

    def forward(
        self,
        query: torch.Tensor,
        context: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        keys, values = kv if kv is not None else self.project_kv(query if context is None else context)
        b, q, _ = query.shape
        qh = self.q(query).view(b, q, self.heads, self.head_dim).transpose(1, 2)
        # fused kernel; same maths as ``scores`` (differentiable in the bias too)
        out = F.scaled_dot_product_attention(
            qh, keys, values, attn_mask=bias, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out(out.transpose(1, 2).reshape(b, q, self.heads * self.head_dim))


class FeedForward(nn.Module):
    """Position-wise FFN: Linear(H, m*H) -> GELU -> Linear(m*H, H)."""

    def __init__(self, hidden: int, mult: int = 4):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden, mult * hidden), nn.GELU(), nn.Linear(mult * hidden, hidden))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class DistanceBias(nn.Module):
    """GASA's spatial term ``w * D + b`` from the pairwise partial-graph distances D (metres).

    ``shared=True`` (DUET ``sprel_linear = nn.Linear(1, 1)``): one scalar (w, b) for every head and
    layer; otherwise one (w, b) per layer and head. ``forward(D [B, S, S], layer)`` -> bias
    [B, 1|h, S, S] to add to the attention logits.
    """

    def __init__(self, layers: int, heads: int, shared: bool = True):
        super().__init__()
        self.shared = shared
        shape = (1, 1) if shared else (layers, heads)
        self.weight = nn.Parameter(torch.zeros(shape))
        self.bias = nn.Parameter(torch.zeros(shape))

    def forward(self, dists: torch.Tensor, layer: int = 0) -> torch.Tensor:
        row = 0 if self.shared else layer
        w, b = self.weight[row], self.bias[row]  # [1|h]
        return dists[:, None] * w[None, :, None, None] + b[None, :, None, None]


class GASA(nn.Module):
    """Graph-aware self-attention (ATD Eq. 9; DUET ``visn_self_att`` with ``graph_sprels``):

        GASA(V) = softmax(V W_q (V W_k)^T / sqrt(d) + w * D + b) V W_v

    ``forward(nodes [B, S, H], key_bias [B, 1, 1, S] (mask), graph_bias [B, 1|h, S, S] | None)``.
    """

    def __init__(self, hidden: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.attn = MultiHeadAttention(hidden, heads, dropout)

    @staticmethod
    def logit_bias(key_bias: torch.Tensor, graph_bias: torch.Tensor | None) -> torch.Tensor:
        return key_bias if graph_bias is None else key_bias + graph_bias

    def attention(self, nodes, key_bias, graph_bias=None) -> torch.Tensor:
        """Attention probabilities [B, h, S, S] (for inspection and tests)."""
        keys, _ = self.attn.project_kv(nodes)
        return self.attn.scores(nodes, keys, self.logit_bias(key_bias, graph_bias))

    def forward(self, nodes, key_bias, graph_bias=None) -> torch.Tensor:
        return self.attn(nodes, bias=self.logit_bias(key_bias, graph_bias))


class TransformerBlock(nn.Module):
    """Pre-LN self-attention block: x = x + drop(Attn(LN(x))); x = x + drop(FFN(LN(x))).

    ``forward(x [B, P, H], key_bias [B, 1, 1, P])`` -> [B, P, H]. Dropout sits on the residual
    branches only (no attention-probability dropout: on CPU every dropout mask costs RNG time).
    """

    def __init__(self, hidden: int, heads: int, ffn_mult: int = 4, dropout: float = 0.0):
        super().__init__()
        self.norm_a = nn.LayerNorm(hidden)
        self.attn = MultiHeadAttention(hidden, heads)
        self.norm_f = nn.LayerNorm(hidden)
        self.ffn = FeedForward(hidden, ffn_mult)
        self.drop = nn.Dropout(dropout)

    def forward(self, x, key_bias):
        x = x + self.drop(self.attn(self.norm_a(x), bias=key_bias))
        return x + self.drop(self.ffn(self.norm_f(x)))


class CrossModalGraphLayer(nn.Module):
    """One cross-modal graph layer (DUET ``GraphLXRTXLayer``, pre-LN, dropout on residual branches):

        x = x + CrossAttn(LN(x), text)       # node -> instruction tokens
        x = x + GASA(LN(x), w * D + b)       # graph-aware self-attention over [STOP] + nodes
        x = x + FFN(LN(x))

    ``forward(x [B, S, H], text_kv (keys, values [B, h, L, d]), text_bias [B, 1, 1, L],
    node_bias [B, 1, 1, S], graph_bias [B, 1|h, S, S] | None)`` -> [B, S, H].
    """

    def __init__(self, hidden: int, heads: int, ffn_mult: int = 4, dropout: float = 0.0):
        super().__init__()
        self.norm_x = nn.LayerNorm(hidden)
        self.cross = MultiHeadAttention(hidden, heads)
        self.norm_s = nn.LayerNorm(hidden)
        self.gasa = GASA(hidden, heads)
        self.norm_f = nn.LayerNorm(hidden)
        self.ffn = FeedForward(hidden, ffn_mult)
        self.drop = nn.Dropout(dropout)

    def forward(self, x, text_kv, text_bias, node_bias, graph_bias=None):
        x = x + self.drop(self.cross(self.norm_x(x), bias=text_bias, kv=text_kv))
        x = x + self.drop(self.gasa(self.norm_s(x), node_bias, graph_bias))
        return x + self.drop(self.ffn(self.norm_f(x)))


class PanoramaEncoder(nn.Module):
    """View tokens of one panorama (DUET ``ImageEmbeddings`` + ``pano_encoder``).

    token = LN(LN(W_img f) + LN(W_ang a) + E_nav[type]) -> dropout -> ``layers`` pre-LN
    :class:`TransformerBlock` -> LN. ``forward(feats [B, P, D], angles [B, P, 4], nav_types [B, P] (1 candidate, 0 other),
    mask [B, P] bool)`` -> [B, P, H].
    """

    def __init__(
        self,
        feat_dim: int,
        hidden: int,
        heads: int,
        layers: int,
        ffn_mult: int = 4,
        dropout: float = 0.0,
        feat_dropout: float = 0.0,
    ):
        super().__init__()
        self.feat_drop = nn.Dropout(feat_dropout)
        self.img = nn.Sequential(nn.Linear(feat_dim, hidden), nn.LayerNorm(hidden))
        self.ang = nn.Sequential(nn.Linear(4, hidden), nn.LayerNorm(hidden))
        self.nav_type = nn.Embedding(2, hidden)
        self.norm_in = nn.LayerNorm(hidden)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(TransformerBlock(hidden, heads, ffn_mult, dropout) for _ in range(layers))
        self.norm_out = nn.LayerNorm(hidden) if layers > 0 else nn.Identity()

    def forward(self, feats, angles, nav_types, mask):
        x = self.img(self.feat_drop(feats)) + self.ang(angles) + self.nav_type(nav_types)
        x = self.drop(self.norm_in(x))
        bias = additive_mask(mask, x.dtype)
        for block in self.blocks:
            x = block(x, bias)
        return self.norm_out(x)


class ActionHead(nn.Module):
    """Navigation logits (DUET ``ClsPrediction``): Linear -> ReLU -> LN -> Linear(H, 1) per token.

    ``forward(x [B, S, H], allowed [B, S] bool)`` -> logits [B, S], -inf where not allowed.
    """

    def __init__(self, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.LayerNorm(hidden), nn.Linear(hidden, 1))

    def forward(self, x, allowed):
        return self.net(x).squeeze(-1).masked_fill(~allowed, float("-inf"))


@runtime_checkable
class NodeFusion(Protocol):
    """Extension point: fuse node embeddings with extra per-step tokens before the graph layers.

    This is where ATD's MCA (Eq. 8, ``V_fusion = MCA(V_ATD, V_vis)``) plugs in: node embeddings are
    the query, the SGCA output tokens of the current step the key/value. An implementation is an
    ``nn.Module`` given to :class:`GraphPolicy` as ``injection=``; its
    parameters are then part of the policy (optimised, checkpointed).

    ``__call__(node_emb [B, S, H], extra_tokens [B, M, H_extra], extra_mask [B, M] bool)`` -> [B, S, H]
    (S = 1 + N: the STOP token is row 0; padding rows are ignored downstream).
    """

    def __call__(
        self, node_emb: torch.Tensor, extra_tokens: torch.Tensor, extra_mask: torch.Tensor
    ) -> torch.Tensor: ...


# ---- the policy -----------------------------------------------------------------------------------


@dataclass
class TextContext:
    """Projected instruction tokens and per-layer cross-attention keys/values for B episodes.

    Attributes:
        tokens: [B, L, H] projected instruction tokens.
        mask: [B, L] bool, True on real tokens.
        kv: per graph layer, (keys, values) [B, h, L, d].
    """

    tokens: torch.Tensor
    mask: torch.Tensor
    kv: list[tuple[torch.Tensor, torch.Tensor]]

    def select(self, rows: torch.Tensor) -> TextContext:
        """The sub-batch of ``rows`` [B'] (long)."""
        return TextContext(self.tokens[rows], self.mask[rows], [(k[rows], v[rows]) for k, v in self.kv])

    @property
    def bias(self) -> torch.Tensor:
        return additive_mask(self.mask, self.tokens.dtype)


@dataclass
class NavOutput:
    """Result of one ``navigate`` call.

    Attributes:
        logits: [B, S] action logits over ``[STOP] + nodes`` (-inf on visited nodes and padding).
        states: [B, S] x H final graph-token states.
    """

    logits: torch.Tensor
    states: torch.Tensor


class GraphPolicy(nn.Module):
    """The graph-based navigation policy.

    Args:
        cfg: model sizes (:class:`PolicyConfig`).
        feat_dim: D, width of the view features.
        text_dim: D_txt, width of the instruction encoder's tokens (384 for MiniLM).
        injection: optional :class:`NodeFusion` module applied to ``[STOP] + nodes`` before the graph
            layers when ``navigate`` gets ``extra_tokens``; None (default) = the plain baseline.
    """

    def __init__(self, cfg: PolicyConfig, feat_dim: int, text_dim: int, injection: nn.Module | None = None):
        super().__init__()
        h = cfg.hidden_size
        self.cfg, self.feat_dim, self.text_dim = cfg, feat_dim, text_dim
        self.text_proj = nn.Sequential(nn.Linear(text_dim, h), nn.LayerNorm(h))
        self.panorama = PanoramaEncoder(
            feat_dim, h, cfg.num_heads, cfg.pano_layers, cfg.ffn_mult, cfg.dropout, cfg.feat_dropout
        )
        self.stop_embed = nn.Parameter(torch.zeros(h))
        self.step_embed = nn.Embedding(cfg.max_step_embed, h)
        self.pos_embed = nn.Sequential(nn.Linear(POS_DIM, h), nn.LayerNorm(h))
        self.node_norm = nn.LayerNorm(h)
        self.node_drop = nn.Dropout(cfg.dropout)
        self.layers = nn.ModuleList(
            CrossModalGraphLayer(h, cfg.num_heads, cfg.ffn_mult, cfg.dropout) for _ in range(cfg.graph_layers)
        )
        self.distance_bias = DistanceBias(cfg.graph_layers, cfg.num_heads, cfg.gasa_shared) if cfg.gasa else None
        self.final_norm = nn.LayerNorm(h)
        self.head = ActionHead(h)
        if injection is not None and not isinstance(injection, NodeFusion):
            raise TypeError("injection must be callable as injection(node_emb, extra_tokens, extra_mask)")
        self.injection = injection
        self.apply(self._init)
        if hasattr(injection, "start_as_identity"):  # ATD's MCA: an untrained injection changes nothing
            injection.start_as_identity()

    @staticmethod
    def _init(m: nn.Module) -> None:
        # BERT-style initialisation, as DUET's init_weights
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    # ---- instruction -------------------------------------------------------------------------
    def prepare_text(self, tokens: torch.Tensor, mask: torch.Tensor) -> TextContext:
        """Project frozen encoder tokens [B, L, D_txt] (mask [B, L] bool) and cache per-layer K/V."""
        x = self.text_proj(tokens)
        return TextContext(x, mask, [layer.cross.project_kv(x) for layer in self.layers])

    # ---- panorama ----------------------------------------------------------------------------
    def encode_panorama(self, feats, angles, nav_types, mask) -> torch.Tensor:
        """View tokens [B, P, H] from feats [B, P, D], angles [B, P, 4], nav_types [B, P] long,
        mask [B, P] bool (candidate tokens first, see ``rollout.panorama_inputs``)."""
        return self.panorama(feats, angles, nav_types, mask)

    @staticmethod
    def gather_nodes(bank: torch.Tensor, graph: GraphBatch) -> torch.Tensor:
        """Node image embeddings [B, N, H] = sum_k w[b, n, k] * bank[src[b, n, k]] (bank [Z, H])."""
        return (bank[graph.node_sources] * graph.node_weights.unsqueeze(-1)).sum(2)

    # ---- navigation --------------------------------------------------------------------------
    def node_embeddings(self, node_img: torch.Tensor, graph: GraphBatch) -> torch.Tensor:
        """``[STOP] + nodes`` input tokens [B, S, H]: image + step + position embeddings."""
        b = node_img.shape[0]
        img = torch.cat([self.stop_embed.expand(b, 1, -1), node_img], 1)
        x = (
            img
            + self.step_embed(graph.step_ids.clamp(max=self.cfg.max_step_embed - 1))
            + self.pos_embed(graph.pos_feats)
        )
        return self.node_drop(self.node_norm(x))

    def navigate(
        self,
        text: TextContext,
        node_img: torch.Tensor,
        graph: GraphBatch,
        extra_tokens: torch.Tensor | None = None,
        extra_mask: torch.Tensor | None = None,
    ) -> NavOutput:
        """Action logits over ``[STOP] + nodes``.

        Args:
            text: the batch's :class:`TextContext` (same B rows as ``graph``).
            node_img: [B, N, H] node image embeddings (``gather_nodes``).
            graph: the batch's :class:`GraphBatch` (S = 1 + N).
            extra_tokens: optional per-step tokens for ``injection``: a tensor [B, M, H_extra], or what the
                injection takes (ATD: :class:`~textdreamer.policy.atd.BrainTokens`, the brains' states).
            extra_mask: [B, M] bool for a tensor ``extra_tokens`` (default all True).
        Returns:
            :class:`NavOutput` with logits [B, S] (-inf on visited nodes and padding) and states [B, S, H].
        """
        x = self.node_embeddings(node_img, graph)
        if self.injection is not None and extra_tokens is not None:
            if extra_mask is None and isinstance(extra_tokens, torch.Tensor):
                extra_mask = torch.ones(extra_tokens.shape[:2], dtype=torch.bool, device=extra_tokens.device)
            x = self.injection(x, extra_tokens, extra_mask)
        node_bias = additive_mask(graph.mask, x.dtype)
        text_bias = text.bias
        for i, layer in enumerate(self.layers):
            graph_bias = self.distance_bias(graph.pair_dists, i) if self.distance_bias is not None else None
            x = layer(x, text.kv[i], text_bias, node_bias, graph_bias)
        x = self.final_norm(x)
        return NavOutput(logits=self.head(x, graph.action_mask), states=x)
