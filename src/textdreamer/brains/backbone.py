"""The frozen LM backbone: one loader for every LM a brain runs on.

Encoder-decoder: a Flan-T5, an InstructBLIP-Flan-T5 or a MiniLM-T5 checkpoint directory. Decoder-only
(InstructBLIP-Vicuna's layout, :mod:`.brain`): any local causal-LM directory transformers knows
(``model_type`` llama, mistral, gemma3_text, qwen2, ...: SmolLM2, Vicuna, Gemma; the packaged LLMs
converted by :mod:`.llm_sources`) and InstructBLIP-Vicuna checkpoints (a causal ``text_config``).

Two sources, one code path: the embedded LM (``textdreamer lm pretrain``) is saved with
``save_pretrained`` as a plain ``T5ForConditionalGeneration`` directory, exactly like a downloaded
Flan-T5, so both load through :func:`load_backbone`. An InstructBLIP directory
(``InstructBlipForConditionalGeneration.save_pretrained``) is read selectively from its safetensors:
``language_model.*`` becomes the T5, and ``qformer.*``, ``query_tokens`` and ``language_projection.*``
become :class:`QFormerInit`, the starting point of a brain. The vision tower is never loaded (the brains
cross-attend to pre-extracted view features instead). A ``model_type: "minilm_t5"`` directory
(:mod:`.minilm_lm`: the packaged pretrained MiniLM-L6 as the encoder, a T5 decoder of width 384, the
MiniLM WordPiece tokenizer) loads as a :class:`~.minilm_lm.MiniLMT5ForConditionalGeneration`, which the
brains use exactly like a T5.

The returned LM is frozen: ``requires_grad`` False on every parameter and eval mode. :func:`lm_width`,
:func:`is_decoder_only` and :func:`lm_states` read any of them the same way.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import safe_open
from transformers import (
    AutoConfig,
    AutoModelForCausalLM,
    AutoTokenizer,
    InstructBlipConfig,
    InstructBlipQFormerConfig,
    T5Config,
    T5ForConditionalGeneration,
)
from transformers.activations import GELUTanh, NewGELUActivation
from transformers.models.auto.modeling_auto import MODEL_FOR_CAUSAL_LM_MAPPING_NAMES as CAUSAL_LMS

from ..checkpoint import check_safetensors
from ..errors import DataError
from .llm_sources import is_source, source_dir
from .minilm_lm import MODEL_TYPE as MINILM_T5
from .minilm_lm import load_minilm_t5


@dataclass
class QFormerInit:
    """Q-Former starting state from an InstructBLIP checkpoint.

    Attributes:
        config: the checkpoint's Q-Former config (``encoder_hidden_size`` = its vision width).
        qformer: ``InstructBlipQFormerModel`` state dict.
        query_tokens: [1, n, d1] learned queries.
        language_projection: state dict of the Linear(d1 -> d_lm).
    """

    config: InstructBlipQFormerConfig
    qformer: dict
    query_tokens: torch.Tensor
    language_projection: dict


@dataclass
class Backbone:
    """A frozen T5 (or MiniLM-T5) with its tokenizer, plus the Q-Former state when the source was InstructBLIP.

    ``qformer_tokenizer`` tokenizes the Q-Former's instruction input: the checkpoint's own
    ``qformer_tokenizer/`` (InstructBLIP processors save a BERT tokenizer there) or the LM tokenizer.
    ``fingerprint`` is a short hash of the checkpoint's config and weight files (names and sizes).
    """

    tokenizer: object
    lm: torch.nn.Module  # T5ForConditionalGeneration, MiniLMT5ForConditionalGeneration or a *ForCausalLM
    qformer_init: QFormerInit | None
    qformer_tokenizer: object
    kind: str  # "t5", "instructblip", "minilm_t5", or a causal LM's model_type ("llama", "gemma3_text", ...)
    path: Path
    fingerprint: str

    @property
    def d_model(self) -> int:
        return lm_width(self.lm)

    @property
    def decoder_only(self) -> bool:
        return is_decoder_only(self.lm)


def lm_width(lm: torch.nn.Module) -> int:
    """d_lm: the width of the LM's token states (T5 ``d_model``, a causal LM's ``hidden_size``)."""
    return getattr(lm.config, "d_model", None) or lm.config.hidden_size


def is_decoder_only(lm: torch.nn.Module) -> bool:
    """A causal LM (no encoder): E_t are its hidden states over the input, text continues it."""
    return not getattr(lm.config, "is_encoder_decoder", False)


def lm_states(lm: torch.nn.Module, attention_mask: torch.Tensor, **inputs) -> torch.Tensor:
    """The frozen LM's states of an input (``input_ids`` or ``inputs_embeds`` [B, L, d_lm]): the T5 encoder's
    output, or a causal LM's last hidden states (after its final norm); [B, L, d_lm]."""
    if is_decoder_only(lm):
        return lm.base_model(attention_mask=attention_mask, use_cache=False, **inputs).last_hidden_state
    return lm.get_encoder()(attention_mask=attention_mask, **inputs).last_hidden_state


def _weight_files(path: Path) -> list[Path]:
    index = path / "model.safetensors.index.json"
    if index.is_file():
        try:
            names = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        except (json.JSONDecodeError, KeyError):
            raise DataError(index, "weight_map", "malformed safetensors index") from None
        files = [path / n for n in names]
    elif (path / "model.safetensors").is_file():
        files = [path / "model.safetensors"]
    else:
        raise DataError(path, "model.safetensors", "no safetensors weights (pickle checkpoints are not loaded)")
    return files


def _read_prefixed(files: list[Path], prefixes: tuple[str, ...]) -> dict[str, torch.Tensor]:
    out = {}
    for f in files:
        with safe_open(str(f), framework="pt") as st:
            for k in st.keys():
                if k.startswith(prefixes):
                    out[k] = st.get_tensor(k)
    return out


def _strip(sd: dict, prefix: str) -> dict:
    return {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}


def freeze(lm: torch.nn.Module) -> torch.nn.Module:
    """No gradients, eval mode, and T5's ``gelu_new`` as one fused kernel: the same tanh approximation
    (rounding differs in the last float bits) without the five elementwise passes of the Python formula,
    a sixth of a brain's encoder time on CPU."""
    lm.requires_grad_(False)
    for parent in list(lm.modules()):
        for name, child in parent.named_children():
            if isinstance(child, NewGELUActivation):
                setattr(parent, name, GELUTanh())
    return lm.eval()


def _fingerprint(path: Path, files: list[Path]) -> str:
    h = hashlib.sha256((path / "config.json").read_bytes())
    for f in files:
        h.update(f"{f.name}:{f.stat().st_size}".encode())
    return h.hexdigest()[:16]


def _load_tokenizer(path: Path, where: str):
    try:
        return AutoTokenizer.from_pretrained(str(path))
    except (OSError, ValueError, TypeError) as e:
        raise DataError(
            path, where, f"cannot load tokenizer ({type(e).__name__}: {str(e).splitlines()[0][:160]})"
        ) from None


def _causal_language_model(path: Path, cfg, files: list[Path]) -> torch.nn.Module:
    """The causal LM of an InstructBLIP-Vicuna checkpoint from its ``language_model.*`` weights."""
    lm = AutoModelForCausalLM.from_config(cfg.text_config, dtype=torch.float32)
    sd = _strip(_read_prefixed(files, ("language_model.",)), "language_model.")
    missing, unexpected = lm.load_state_dict(sd, strict=False)
    bad = [k for k in missing if not (k == "lm_head.weight" and cfg.text_config.tie_word_embeddings)]
    if bad or unexpected:
        raise DataError(
            path,
            "model.safetensors",
            f"incomplete language_model weights (missing {bad[:3]}, unexpected {unexpected[:3]})",
        )
    lm.tie_weights()
    return lm


def load_backbone(path: str | Path) -> Backbone:
    """Load a local LM checkpoint directory (tokenizer included): Flan-T5, InstructBLIP (Flan-T5 or Vicuna),
    MiniLM-T5, or any causal LM (``*ForCausalLM``: LLaMA, Vicuna, SmolLM, Gemma, ...); or the name of a packaged
    LLM (:mod:`.llm_sources`: ``smollm2``, ``gemma3-270m``), converted once into a directory of the work dir."""
    path = source_dir(str(path)) if is_source(path) else Path(path)
    cfg_file = path / "config.json"
    if not cfg_file.is_file():
        raise DataError(path, "config.json", "not a checkpoint directory")
    try:
        raw = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as e:
        raise DataError(cfg_file, f"line {e.lineno}", "malformed JSON") from None
    kind = raw.get("model_type")
    if kind not in ("t5", "instructblip", MINILM_T5) and kind not in CAUSAL_LMS:
        raise DataError(
            cfg_file, "model_type", f"expected t5, instructblip, {MINILM_T5} or a causal LM (llama, ...), got {kind!r}"
        )
    files = _weight_files(path)
    tokenizer = _load_tokenizer(path, "tokenizer")
    for f in files:  # a truncated or damaged weight file: one line naming it
        check_safetensors(f)
    if tokenizer.pad_token_id is None and tokenizer.eos_token_id is not None:
        tokenizer.pad_token = tokenizer.eos_token  # (causal LM tokenizers often have none; pads are masked)
    if kind == "t5":
        lm = T5ForConditionalGeneration.from_pretrained(str(path), dtype=torch.float32)
        qinit, qtok = None, tokenizer
    elif kind == MINILM_T5:
        lm, qinit, qtok = load_minilm_t5(path), None, tokenizer
        if tokenizer.eos_token_id is None:
            raise DataError(
                path, "tokenizer", "MiniLM-T5 tokenizer has no eos token (minilm_lm.minilm_tokenizer sets [SEP])"
            )
    elif kind == "instructblip":
        cfg = InstructBlipConfig.from_pretrained(str(path))
        text_kind = cfg.text_config.model_type
        if not isinstance(cfg.text_config, T5Config) and text_kind not in CAUSAL_LMS:
            raise DataError(cfg_file, "text_config.model_type", f"expected t5 or a causal LM, got {text_kind}")
        sd = _read_prefixed(files, ("qformer.", "query_tokens", "language_projection."))
        bad, unexpected = [], []
        if text_kind in CAUSAL_LMS:  # InstructBLIP-Vicuna
            lm = _causal_language_model(path, cfg, files)
        else:
            lm = T5ForConditionalGeneration(cfg.text_config)
            lm_sd = _strip(_read_prefixed(files, ("language_model.",)), "language_model.")
            missing, unexpected = lm.load_state_dict(lm_sd, strict=False)
            tied = {"encoder.embed_tokens.weight", "decoder.embed_tokens.weight"}
            if cfg.text_config.tie_word_embeddings:
                tied.add("lm_head.weight")
            lm.tie_weights()
            bad = [k for k in missing if k not in tied]
        if bad or unexpected or "query_tokens" not in sd:
            raise DataError(
                path,
                "model.safetensors",
                f"incomplete InstructBLIP weights (missing {bad[:3]}, "
                f"unexpected {list(unexpected)[:3]}, query_tokens {'query_tokens' in sd})",
            )
        qinit = QFormerInit(
            config=cfg.qformer_config,
            qformer=_strip(sd, "qformer."),
            query_tokens=sd["query_tokens"].float(),
            language_projection=_strip(sd, "language_projection."),
        )
        qdir = path / "qformer_tokenizer"
        qtok = _load_tokenizer(qdir, "qformer_tokenizer") if qdir.is_dir() else tokenizer
    else:  # a causal LM
        try:
            AutoConfig.from_pretrained(str(path))
        except (ValueError, KeyError, TypeError) as e:
            raise DataError(cfg_file, "model_type", f"not a {kind} config ({str(e).splitlines()[0][:160]})") from None
        lm, qinit, qtok = AutoModelForCausalLM.from_pretrained(str(path), dtype=torch.float32), None, tokenizer
    lm = freeze(lm.float())
    if tokenizer.pad_token_id is None:
        raise DataError(path, "tokenizer", "tokenizer has no pad token")
    return Backbone(
        tokenizer=tokenizer,
        lm=lm,
        qformer_init=qinit,
        qformer_tokenizer=qtok,
        kind=kind,
        path=path,
        fingerprint=_fingerprint(path, files),
    )
