"""Tiny random-weight checkpoints of the kinds the backbone loader accepts (for tests and benchmarks).

``save_tiny_t5`` writes a ``T5ForConditionalGeneration`` directory, ``save_tiny_llama`` a
``LlamaForCausalLM`` one (the decoder-only layout of SmolLM2 / Vicuna) and ``save_tiny_instructblip`` an
``InstructBlipForConditionalGeneration`` one (with a tiny vision tower, and a ``qformer_tokenizer/``
like InstructBLIP's processor saves), each with a tokenizer trained on ``texts``.
"""

from __future__ import annotations

from pathlib import Path

import torch
from transformers import (
    InstructBlipConfig,
    InstructBlipForConditionalGeneration,
    InstructBlipQFormerConfig,
    InstructBlipVisionConfig,
    LlamaConfig,
    LlamaForCausalLM,
    T5Config,
    T5ForConditionalGeneration,
)

from .tokenizer import train_tokenizer

DEFAULT_TEXTS = [
    "walk past the kitchen and turn left into the bedroom",
    "go up the stairs and stop in the office",
    "a living room with a red sofa and a lamp",
    "done: nothing yet; now: walk past the sofa; next landmark: stairs",
    "left: a bedroom with a bed; ahead: a hallway with stairs",
] * 4


def _t5_config(tokenizer, d_model: int = 32, init_factor: float = 1.0) -> T5Config:
    return T5Config(
        vocab_size=len(tokenizer),
        d_model=d_model,
        d_ff=2 * d_model,
        d_kv=16,
        num_layers=2,
        num_decoder_layers=2,
        num_heads=2,
        feed_forward_proj="gated-gelu",
        tie_word_embeddings=False,
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=tokenizer.eos_token_id,
        decoder_start_token_id=tokenizer.pad_token_id,
        initializer_factor=init_factor,
    )


def save_tiny_t5(out: str | Path, texts: list[str] = DEFAULT_TEXTS, seed: int = 0, d_model: int = 32) -> Path:
    """A random 2+2-layer T5 of width ``d_model`` plus its tokenizer, saved with save_pretrained."""
    out = Path(out)
    tok = train_tokenizer(texts, vocab_size=160, extra_ids=8)
    torch.manual_seed(seed)
    T5ForConditionalGeneration(_t5_config(tok, d_model)).save_pretrained(str(out))
    tok.save_pretrained(str(out))
    return out


def save_tiny_llama(out: str | Path, texts: list[str] = DEFAULT_TEXTS, seed: int = 0, hidden: int = 32) -> Path:
    """A random 2-layer LLaMA causal LM of width ``hidden`` plus its tokenizer (with a ``<s>`` bos added),
    saved with save_pretrained."""
    out = Path(out)
    tok = train_tokenizer(texts, vocab_size=160, extra_ids=0)
    tok.add_special_tokens({"bos_token": "<s>"})
    cfg = LlamaConfig(
        vocab_size=len(tok),
        hidden_size=hidden,
        intermediate_size=2 * hidden,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        max_position_embeddings=512,
        tie_word_embeddings=True,
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
    )
    torch.manual_seed(seed)
    LlamaForCausalLM(cfg).save_pretrained(str(out))
    tok.save_pretrained(str(out))
    return out


def save_tiny_instructblip(
    out: str | Path,
    texts: list[str] = DEFAULT_TEXTS,
    seed: int = 0,
    qformer_hidden: int = 32,
    num_query_tokens: int = 4,
) -> Path:
    """A random InstructBLIP-Flan-T5 (tiny vision, Q-Former and T5) plus tokenizers, saved with save_pretrained."""
    out = Path(out)
    tok = train_tokenizer(texts, vocab_size=160, extra_ids=8)
    vision = InstructBlipVisionConfig(
        hidden_size=24, intermediate_size=48, num_hidden_layers=1, num_attention_heads=2, image_size=28, patch_size=14
    )
    qformer = InstructBlipQFormerConfig(
        vocab_size=len(tok),
        hidden_size=qformer_hidden,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=2 * qformer_hidden,
        max_position_embeddings=64,
        pad_token_id=tok.pad_token_id,
    )
    cfg = InstructBlipConfig(
        vision_config=vision.to_dict(),
        qformer_config=qformer.to_dict(),
        text_config=_t5_config(tok).to_dict(),
        num_query_tokens=num_query_tokens,
    )
    torch.manual_seed(seed)
    model = InstructBlipForConditionalGeneration(cfg)
    with torch.no_grad():
        model.query_tokens.normal_(0, 0.02)
    model.save_pretrained(str(out))
    tok.save_pretrained(str(out))
    tok.save_pretrained(str(out / "qformer_tokenizer"))
    return out
