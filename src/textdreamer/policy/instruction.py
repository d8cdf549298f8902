"""Instruction encoders behind one interface, and a cache of their tokens keyed by instruction text.

The policy never sees an encoder directly: it gets token states [B, L, D_txt] and a mask from an
:class:`InstructionEncoder` (frozen: no gradients flow back). The baseline uses frozen MiniLM token
states; ATD will plug in the brains' LM encoder with the same two members (``dim``, ``encode``).
Because the encoder is frozen, tokens are computed once per instruction and cached by
``{instr_id}#{text digest}`` (:func:`~textdreamer.data.annotations.text_key`; trimmed to their length, float16
on the host): an instr_id alone names another text in another dataset (R4R's ``0_0`` is not R2R's). With a store directory (:class:`InstructionStore`,
``{root work}/instructions/{encoder fingerprint}/``) they are computed once per dataset split and
machine, like the view features: every later run and evaluation reads them from HDF5.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import uuid
from functools import cache
from pathlib import Path
from typing import Protocol, runtime_checkable

import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..brains.backbone import lm_states, load_backbone
from ..brains.trained import lm_path
from ..data.annotations import text_key
from ..data.text_encoder import MiniLMEncoder
from ..errors import ConfigError, DataError
from ..policy_config import TEXT_ENCODERS as ENCODERS


@runtime_checkable
class InstructionEncoder(Protocol):
    """A frozen instruction encoder.

    Attributes:
        dim: D_txt, width of the token states.
    ``encode(texts)`` -> (tokens [B, L, D_txt] float, mask [B, L] bool), L = longest text in tokens.
    """

    dim: int

    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]: ...


@cache
def weights_fingerprint(model_dir: str, *extra: str) -> str:
    """sha256 (16 hex) of a model directory's config and weight files' bytes, plus ``extra`` settings:
    any change of the weights (even at the same size) gives another fingerprint."""
    path = Path(model_dir)
    h = hashlib.sha256("|".join(extra).encode())
    files = sorted(
        f for f in path.iterdir() if f.is_file() and (f.suffix in (".safetensors", ".bin") or f.name == "config.json")
    )
    for f in files:
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 22), b""):
                h.update(chunk)
    return h.hexdigest()[:16]


class MiniLMInstructionEncoder:
    """Frozen all-MiniLM-L6-v2 token states (``data.text_encoder.MiniLMEncoder``), D_txt = 384."""

    def __init__(self, max_len: int = 80, device: str = "cpu"):
        self.max_len = max_len
        self._enc = MiniLMEncoder(device=device)
        self.dim = self._enc.dim

    @property
    def fingerprint(self) -> str:
        return weights_fingerprint(str(self._enc.path), "minilm", str(self.max_len))

    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        return self._enc.encode_tokens(list(texts), self.max_len)


class LMInstructionEncoder:
    """The frozen LM of the brains (its T5 encoder's states, or a causal LM's hidden states), D_txt = d_lm
    (paper Sec. 3.2)."""

    def __init__(self, lm_dir: str, max_len: int = 80):
        backbone = load_backbone(lm_dir)
        self.tokenizer, self.max_len = backbone.tokenizer, max_len
        self.lm = backbone.lm
        self.dim = backbone.d_model
        self.path = backbone.path

    @property
    def fingerprint(self) -> str:
        return weights_fingerprint(str(self.path), "lm-encoder", str(self.max_len))

    @torch.no_grad()
    def encode(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        enc = self.tokenizer(list(texts), padding=True, truncation=True, max_length=self.max_len, return_tensors="pt")
        hidden = lm_states(self.lm, enc["attention_mask"], input_ids=enc["input_ids"])
        return hidden.float(), enc["attention_mask"].bool()


def lm_of_brains(cfg) -> str:
    """``policy.lm``, else the LM recorded by the first brain of ``cfg`` (its state.json)."""
    if cfg.lm:
        return cfg.lm
    for path in (cfg.state_brain, cfg.imagination_brain):
        if path and (Path(path) / "state.json").is_file():
            return str(lm_path(path, json.loads((Path(path) / "state.json").read_text())))
    raise ConfigError(
        "policy.text_encoder=lm needs policy.lm (an LM checkpoint directory) or a trained brain "
        "(policy.state_brain / policy.imagination_brain)"
    )


def instruction_cache(encoder: InstructionEncoder, work_dir: str | Path | None) -> InstructionCache:
    """An :class:`InstructionCache` backed by the store under ``work_dir`` (a dataset root's work
    directory) when the encoder has a ``fingerprint``; in memory only otherwise."""
    store = None
    if work_dir is not None and getattr(encoder, "fingerprint", None):
        store = InstructionStore.for_root(work_dir, encoder)
    return InstructionCache(encoder, store=store)


def make_instruction_encoder(name: str, max_len: int, cfg=None) -> InstructionEncoder:
    """The encoder named by ``policy.text_encoder`` (``cfg``: the PolicyConfig, for ``lm``)."""
    if name == "minilm":
        return MiniLMInstructionEncoder(max_len=max_len)
    if name == "lm":
        if cfg is None:
            raise ConfigError("policy.text_encoder=lm needs the policy config (policy.lm)")
        return LMInstructionEncoder(lm_of_brains(cfg), max_len=max_len)
    raise ConfigError(f"policy.text_encoder: unknown instruction encoder {name!r} (choose from {', '.join(ENCODERS)})")


KEYS = "instr_id#text-sha256"  # what a store part's ids are (the ``keys`` attribute of the parts written since)


class InstructionStore:
    """Instruction token states of one encoder on disk: a directory of HDF5 parts, each written once
    (atomically) and never changed, so several processes can share it.

    Part layout: ``ids`` [n] utf-8 strings (text keys ``{instr_id}#{text digest}``), ``offsets`` [n + 1]
    int64, ``tokens`` [sum L_i, D] float16 (instruction i = ``tokens[offsets[i]:offsets[i+1]]``); attributes
    ``fingerprint``, ``dim`` and ``keys`` (= :data:`KEYS`). The directory name is the encoder's fingerprint:
    another encoder (or other weights) never reads these entries. A part written before the keys held the
    text (no ``keys`` attribute: bare instr_ids, which R2R and R4R share) is not read: its instructions are
    encoded again, with a one-line notice. A part that is not readable is a one-line :class:`DataError`.
    """

    def __init__(self, path: str | Path, fingerprint: str, dim: int):
        self.path, self.fingerprint, self.dim = Path(path), fingerprint, dim
        self._old_parts_noted = False

    @classmethod
    def for_root(cls, work_dir: str | Path, encoder) -> InstructionStore:
        """The store of ``encoder`` under a dataset root's work directory."""
        return cls(Path(work_dir) / "instructions" / encoder.fingerprint, encoder.fingerprint, encoder.dim)

    def parts(self) -> list[Path]:
        return sorted(self.path.glob("part-*.h5")) if self.path.is_dir() else []

    def read(self, wanted: set[str]) -> dict[str, torch.Tensor]:
        """``{instr_id: [L, D] float16}`` for the ids of ``wanted`` that the store holds."""
        out: dict[str, torch.Tensor] = {}
        for part in self.parts():
            if not wanted - out.keys():
                break
            try:
                with h5py.File(part, "r") as f:
                    fp, dim = f.attrs.get("fingerprint"), int(f.attrs.get("dim", -1))
                    if f.attrs.get("keys") != KEYS:
                        self._note_old_part(part)
                        continue
                    ids = [x.decode() if isinstance(x, bytes) else str(x) for x in f["ids"][()]]
                    offsets = f["offsets"][()]
                    rows = [k for k, i in enumerate(ids) if i in wanted and i not in out]
                    tokens = f["tokens"][()] if rows else None
            except (OSError, KeyError, ValueError) as e:
                raise DataError(
                    part, None, f"not a readable instruction store part ({type(e).__name__}); delete it to rebuild"
                ) from None
            if fp != self.fingerprint or dim != self.dim:
                raise DataError(
                    part,
                    "fingerprint",
                    f"written by encoder {fp} (dim {dim}), expected {self.fingerprint} (dim {self.dim})",
                )
            for k in rows:
                out[ids[k]] = torch.from_numpy(tokens[offsets[k] : offsets[k + 1]].copy())
        return out

    def _note_old_part(self, part: Path) -> None:
        if not self._old_parts_noted:
            print(
                f"textdreamer: {part}: keyed by instr_id alone (written before 2026-12-21); not read, "
                "its instructions are encoded again",
                file=sys.stderr,
            )
        self._old_parts_noted = True

    def write(self, entries: dict[str, torch.Tensor]) -> Path | None:
        """Write ``entries`` ({text key: [L, D] float16}) as a new part; returns its path."""
        if not entries:
            return None
        self.path.mkdir(parents=True, exist_ok=True)
        ids = list(entries)
        digest = hashlib.sha256("\n".join(ids).encode()).hexdigest()[:16]
        final = self.path / f"part-{digest}.h5"
        tmp = self.path / f".tmp-{uuid.uuid4().hex}.h5"
        lengths = [entries[i].shape[0] for i in ids]
        try:
            with h5py.File(tmp, "w") as f:
                f.create_dataset("ids", data=np.array(ids, dtype=h5py.string_dtype()))
                f.create_dataset("offsets", data=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64))
                f.create_dataset("tokens", data=torch.cat([entries[i] for i in ids]).numpy())
                f.attrs["fingerprint"], f.attrs["dim"], f.attrs["keys"] = self.fingerprint, self.dim, KEYS
            os.replace(tmp, final)
        finally:
            if tmp.exists():
                tmp.unlink()
        return final


class InstructionCache:
    """Encoded instructions by text key (``{instr_id}#{text digest}``); ``batch`` pads a list of them.

    Args:
        encoder: any :class:`InstructionEncoder`.
        batch_size: texts per encoder call when filling the cache.
        store: optional :class:`InstructionStore`: ``add`` reads what it holds and writes what it
            had to encode, so the encoder runs once per instruction across runs.
    """

    def __init__(self, encoder: InstructionEncoder, batch_size: int = 128, store: InstructionStore | None = None):
        self.encoder, self.batch_size, self.store = encoder, batch_size, store
        self.dim = encoder.dim
        self._tokens: dict[str, torch.Tensor] = {}  # text key -> [L_i, D_txt] float16
        self.encoded = 0  # instructions this cache ran the encoder on (the rest came from the store)

    def __len__(self) -> int:
        return len(self._tokens)

    def add(self, items: list[tuple[str, str]], progress: bool = False, persist: bool = True) -> None:
        """Encode the (instr_id, text) pairs not cached yet (reading the store first, when there is one;
        ``persist``: write what was encoded to the store)."""
        todo_map = {k: text for k, text in ((text_key(i, t), t) for i, t in items) if k not in self._tokens}
        if self.store is not None and todo_map:
            self._tokens.update(self.store.read(set(todo_map)))
            todo_map = {k: text for k, text in todo_map.items() if k not in self._tokens}
        todo = sorted(todo_map.items(), key=lambda kv: len(kv[1]))  # similar lengths per call: less padding
        bar = tqdm(
            total=len(todo), desc="encode instructions", unit="instr", disable=not progress or not todo, mininterval=2.0
        )
        new: dict[str, torch.Tensor] = {}
        for start in range(0, len(todo), self.batch_size):
            chunk = todo[start : start + self.batch_size]
            with torch.no_grad():
                tokens, mask = self.encoder.encode([text for _, text in chunk])
            for (key, _), tok, m in zip(chunk, tokens, mask):
                new[key] = tok[m].to(torch.float16).cpu()
            bar.update(len(chunk))
        bar.close()
        self._tokens.update(new)
        self.encoded += len(new)
        if self.store is not None and persist:
            self.store.write(new)

    def batch(self, instr_ids: list[str], texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(tokens [B, L, D_txt] float32, mask [B, L] bool) of the instructions (instr_id, text); the ones
        not cached yet (e.g. a custom instruction) are encoded and kept in memory, not stored."""
        keys = [text_key(i, t) for i, t in zip(instr_ids, texts, strict=True)]
        missing = [(i, t) for i, t, k in zip(instr_ids, texts, keys) if k not in self._tokens]
        if missing:
            self.add(missing, persist=False)
        rows = [self._tokens[k] for k in keys]
        length = max(r.shape[0] for r in rows)
        out = torch.zeros(len(rows), length, self.dim)
        mask = torch.zeros(len(rows), length, dtype=torch.bool)
        for k, r in enumerate(rows):
            out[k, : r.shape[0]] = r
            mask[k, : r.shape[0]] = True
        return out, mask
