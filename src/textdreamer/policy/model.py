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
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..policy_config import PolicyConfig
from .graph_map import POS_DIM, GraphBatch
from .layers import ActionHead, CrossModalGraphLayer, DistanceBias, NodeFusion, PanoramaEncoder, additive_mask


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
