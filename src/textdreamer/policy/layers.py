"""Building blocks of the graph policy: attention, GASA, the cross-modal graph layer, the panorama
encoder, the action head and the node-fusion extension point.

References: DUET (Chen et al. 2022, ``vilmodel.py``: ``GraphLXRTXLayer``, ``GlobalMapEncoder``,
``ClsPrediction``) and ATD Sec. 3.2 (Eq. 9, GASA). Shapes: B batch, S = 1 + N graph tokens
([STOP] + nodes), L text tokens, P panorama tokens, H hidden, h heads.

All layers are pre-LN (LayerNorm before each residual branch), which trains from scratch without
warmup tricks; DUET's BERT layers are post-LN because they start from LXMERT weights.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import nn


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
    ``nn.Module`` given to :class:`~textdreamer.policy.model.GraphPolicy` as ``injection=``; its
    parameters are then part of the policy (optimised, checkpointed).

    ``__call__(node_emb [B, S, H], extra_tokens [B, M, H_extra], extra_mask [B, M] bool)`` -> [B, S, H]
    (S = 1 + N: the STOP token is row 0; padding rows are ignored downstream).
    """

    def __call__(
        self, node_emb: torch.Tensor, extra_tokens: torch.Tensor, extra_mask: torch.Tensor
    ) -> torch.Tensor: ...
