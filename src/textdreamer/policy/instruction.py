"""Instruction encoders behind one interface, and a per-instr_id cache of their tokens.

The policy never sees an encoder directly: it gets token states [B, L, D_txt] and a mask from an
:class:`InstructionEncoder` (frozen: no gradients flow back). The baseline uses frozen MiniLM token
states; ATD will plug in the brains' LM encoder with the same two members (``dim``, ``encode``).
Because the encoder is frozen, tokens are computed once per instruction and cached by instr_id
(trimmed to their length, float16 on the host).
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from tqdm import tqdm

from ..errors import ConfigError
from .config import TEXT_ENCODERS as ENCODERS


@runtime_checkable
class InstructionEncoder(Protocol):
    """A frozen instruction encoder.

    Attributes:
        dim: D_txt, width of the token states.
    ``encode(texts)`` -> (tokens [B, L, D_txt] float, mask [B, L] bool), L = longest text in tokens.
    """

    dim: int

    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]: ...


class MiniLMInstructionEncoder:
    """Frozen all-MiniLM-L6-v2 token states (``data.text_encoder.MiniLMEncoder``), D_txt = 384."""

    def __init__(self, max_len: int = 80, device: str = "cpu"):
        from ..data.text_encoder import MiniLMEncoder

        self.max_len = max_len
        self._enc = MiniLMEncoder(device=device)
        self.dim = self._enc.dim

    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        return self._enc.encode_tokens(list(texts), self.max_len)


class LMInstructionEncoder:
    """The frozen T5 encoder of an LM checkpoint (the brains' backbone), D_txt = d_model (paper Sec. 3.2)."""

    def __init__(self, lm_dir: str, max_len: int = 80):
        from ..brains.backbone import load_backbone

        backbone = load_backbone(lm_dir)
        self.tokenizer, self.max_len = backbone.tokenizer, max_len
        self.encoder = backbone.lm.get_encoder().eval()
        self.dim = backbone.d_model

    @torch.no_grad()
    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        enc = self.tokenizer(list(texts), padding=True, truncation=True, max_length=self.max_len, return_tensors="pt")
        hidden = self.encoder(input_ids=enc["input_ids"], attention_mask=enc["attention_mask"]).last_hidden_state
        return hidden.float(), enc["attention_mask"].bool()


def lm_of_brains(cfg) -> str:
    """``policy.lm``, else the LM recorded by the first brain of ``cfg`` (its state.json)."""
    import json
    from pathlib import Path
    if cfg.lm:
        return cfg.lm
    for path in (cfg.state_brain, cfg.imagination_brain):
        if path and (Path(path) / "state.json").is_file():
            return json.loads((Path(path) / "state.json").read_text())["lm"]
    raise ConfigError("policy.text_encoder=lm needs policy.lm (an LM checkpoint directory) or a trained brain "
                      "(policy.state_brain / policy.imagination_brain)")


def make_instruction_encoder(name: str, max_len: int, cfg=None) -> InstructionEncoder:
    """The encoder named by ``policy.text_encoder`` (``cfg``: the PolicyConfig, for ``lm``)."""
    if name == "minilm":
        return MiniLMInstructionEncoder(max_len=max_len)
    if name == "lm":
        if cfg is None:
            raise ConfigError("policy.text_encoder=lm needs the policy config (policy.lm)")
        return LMInstructionEncoder(lm_of_brains(cfg), max_len=max_len)
    raise ConfigError(f"policy.text_encoder: unknown instruction encoder {name!r} (choose from {', '.join(ENCODERS)})")


class InstructionCache:
    """Encoded instructions by instr_id; ``batch`` pads a list of them.

    Args:
        encoder: any :class:`InstructionEncoder`.
        batch_size: texts per encoder call when filling the cache.
    """

    def __init__(self, encoder: InstructionEncoder, batch_size: int = 128):
        self.encoder, self.batch_size = encoder, batch_size
        self.dim = encoder.dim
        self._tokens: dict[str, torch.Tensor] = {}  # instr_id -> [L_i, D_txt] float16

    def __len__(self) -> int:
        return len(self._tokens)

    def add(self, items: list[tuple[str, str]], progress: bool = False) -> None:
        """Encode the (instr_id, text) pairs not cached yet."""
        todo = list({iid: text for iid, text in items if iid not in self._tokens}.items())
        todo.sort(key=lambda kv: len(kv[1]))  # similar lengths per call: less padding
        bar = tqdm(total=len(todo), desc="encode instructions", unit="instr", disable=not progress or not todo,
                   mininterval=2.0)
        for start in range(0, len(todo), self.batch_size):
            chunk = todo[start: start + self.batch_size]
            with torch.no_grad():
                tokens, mask = self.encoder.encode([text for _, text in chunk])
            for (iid, _), tok, m in zip(chunk, tokens, mask):
                self._tokens[iid] = tok[m].to(torch.float16).cpu()
            bar.update(len(chunk))
        bar.close()

    def batch(self, instr_ids: list[str], texts: list[str] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(tokens [B, L, D_txt] float32, mask [B, L] bool) for ``instr_ids``; encodes missing ones
        from ``texts`` (KeyError when one is missing and no text is given)."""
        if texts is not None:
            self.add([(i, t) for i, t in zip(instr_ids, texts) if i not in self._tokens])
        rows = [self._tokens[i] for i in instr_ids]
        length = max(r.shape[0] for r in rows)
        out = torch.zeros(len(rows), length, self.dim)
        mask = torch.zeros(len(rows), length, dtype=torch.bool)
        for k, r in enumerate(rows):
            out[k, : r.shape[0]] = r
            mask[k, : r.shape[0]] = True
        return out, mask
