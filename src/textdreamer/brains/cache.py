"""Persistent cache of brain encoder states (State E_t / Imagine E_t) for stage 2.

A brain's ``encode`` depends only on (instruction, viewpoint, heading bin) (see :mod:`inputs`), so its
output is stored once per key ``{instr_id}#{text digest}/{scan}_{viewpoint}_{heading bin}`` (the
instruction's text in the key: an instr_id alone names other texts in other datasets), packed: every write of
the one writer adds a *part*, three contiguous datasets::

    /{brain digest}/@packed/{part:06d}/rows     [R, d_lm] float16   the entries' rows, one after another
    /{brain digest}/@packed/{part:06d}/offsets  [N + 1] int64       entry i is rows[offsets[i]:offsets[i+1]]
    /{brain digest}/@packed/{part:06d}/keys     [N] str             written last: a part without keys is incomplete

A cache opened with ``pool=P`` (the policy's ``policy.brain_tokens``, see ``PolicyConfig.cache_pool``)
keeps each entry as its states mean-pooled into P segments (:func:`pool_tokens`, [<= P, d_lm] instead
of [m, d_lm], ~7x smaller at P = 16), in the group ``/{brain digest}@pool{P}/`` of the same layout;
the brain's unpooled entries in the same file serve it too (pooled when read), so a cache filled
unpooled, or by an earlier version, stays a cache.

Opening the file reads every part's keys and offsets into one in-memory index; a reader maps the rows
(``np.memmap`` of the contiguous dataset), so a hit is a dict lookup and a slice, not an HDF5 group
traversal (about 1 ms a key in the per-key layout of earlier versions, still read:
``/{digest}/{instr_id}/{key}`` datasets). A key written twice reads its newest part. Only the unpadded
rows (mask = 1) are kept; :meth:`EmbeddingCache.get_batch` pads again. A miss is encoded in batches and
returned as stored (rounded to the storage dtype), so a miss and every later hit of the same key return
identical tensors.

Sharing between processes (read-mostly): one writer, any number of readers.
- ``mode="a"`` (writer, e.g. ``fill`` ahead of training): takes an exclusive ``flock`` on
  ``{file}.lock``; a second writer gets a ConfigError. Misses are written to the file.
- ``mode="r"`` (readers, e.g. data-loader workers or parallel evaluation): open the file read-only
  under a shared lock; misses go to a per-process in-memory layer and are never written. While a
  writer holds the file, a reader runs on its in-memory layer alone (and says so once).
Hits and misses are counted (``hits``, ``misses``). The in-memory layer keeps at most ``mem_limit``
entries (least recently used out first, stored float16 as in the file), so a long training run's
memory stays bounded (an entry of [120, 128] is 30 KB). Its entries live in slots of a few large
pages (:class:`SlotStore`): one allocation per entry, evicted and replaced all run long, fragments the
C heap to several times the entries' size.
"""

from __future__ import annotations

import fcntl
import os
import sys
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..data.annotations import Episode, text_key
from ..data.features import FeatureFile
from ..errors import ConfigError, DataError
from .backbone import lm_width
from .brain import Brain
from .directions import heading_bin, move_heading, snap_heading
from .inputs import Observer, Sample
from .trained import load_brain

_WARNED: set[tuple[str, str]] = set()  # (file, message) said once per process (two brains read one file)


def _warn_once(path: Path, what: str) -> None:
    key = (str(path), what)
    if key not in _WARNED:
        _WARNED.add(key)
        print(f"textdreamer: warning: {path}: {what}", file=sys.stderr)


def _first_line(e: Exception) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:200]


class SlotStore:
    """Fixed-size slots [rows, dim] for the in-memory layer, allocated in pages of ``page`` slots.

    ``put(value)`` copies a [m, dim] tensor (m <= rows: the caller checks) into a free slot and returns
    (slot, view); ``free`` gives a slot back. Pages are big single allocations, so entries coming and going do not fragment
    the heap."""

    def __init__(self, rows: int, dim: int, dtype: torch.dtype, page: int = 256):
        self.rows, self.dim, self.dtype, self.page = rows, dim, dtype, page
        self.pages: list[torch.Tensor] = []
        self.free_slots: list[int] = []

    def put(self, value: torch.Tensor) -> tuple[int, torch.Tensor]:
        if not self.free_slots:
            base = len(self.pages) * self.page
            self.pages.append(torch.empty(self.page, self.rows, self.dim, dtype=self.dtype))
            self.free_slots = list(range(base + self.page - 1, base - 1, -1))
        slot = self.free_slots.pop()
        view = self.pages[slot // self.page][slot % self.page, : value.shape[0]]
        view.copy_(value)
        return slot, view

    def free(self, slot: int) -> None:
        self.free_slots.append(slot)


@dataclass(frozen=True)
class Query:
    """One cache key and what is needed to compute it on a miss."""

    instr_id: str
    instruction: str
    scan: str
    viewpoint: str
    heading: float

    def key(self) -> str:
        """The entry's key within one brain's entries: ``{text key}/{scan}_{viewpoint}_{heading bin}``, the
        text key ``{instr_id}#{text digest}`` (:func:`~textdreamer.data.annotations.text_key`)."""
        iid = text_key(self.instr_id, self.instruction).replace("/", "|")
        return f"{iid}/{self.scan}_{self.viewpoint}_{heading_bin(self.heading)}"

    def path(self, digest: str) -> str:
        """The entry's name in the file's per-key layout (read for files of earlier versions)."""
        return f"{digest}/{self.key()}"


PACKED = "@packed"  # the group of the packed parts, beside the per-key groups (no instr_id has an '@')
POOLED = "@pool"  # top-level group ``{digest}@pool{P}``: that brain's states pooled into P segments


def pool_tokens(x: torch.Tensor, mask: torch.Tensor, segments: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of each of ``segments`` contiguous runs of the valid tokens (mask True, a prefix per row).

    x [B, M, D], mask [B, M] bool -> pooled [B, P, D], mask [B, P] (False for a segment with no token,
    when a row has fewer than P valid tokens). Token i of a row with L valid tokens goes to segment
    floor(i * P / L). Pooling P valid tokens into P segments returns them unchanged, so states stored
    pooled (``EmbeddingCache(pool=P)``) and pooled again by the policy are the same tensors.
    """
    if x.shape[1] == segments and bool(mask.all()):  # one token a segment: the identity (pooled entries)
        return x, mask
    lengths = mask.sum(1, keepdim=True).clamp(min=1)  # [B, 1]
    pos = torch.arange(x.shape[1], device=x.device)[None, :]  # [1, M]
    seg = torch.div(pos * segments, lengths, rounding_mode="floor")  # [B, M]
    assign = (seg[:, None, :] == torch.arange(segments, device=x.device)[None, :, None]) & mask[:, None, :]
    weights = assign.to(x.dtype)  # [B, P, M]
    counts = weights.sum(-1, keepdim=True)  # [B, P, 1]
    return weights @ x / counts.clamp(min=1), counts[..., 0] > 0


class EmbeddingCache:
    """HDF5-backed cache of ``brain.encode`` outputs keyed by (brain digest, instr_id, viewpoint, heading bin)."""

    def __init__(
        self,
        path: str | Path,
        brain: Brain,
        observer: Observer,
        mode: str = "r",
        dtype: str = "float16",
        batch_size: int = 32,
        mem_limit: int = 40_000,
        pool: int = 0,
    ):
        if mode not in ("r", "a"):
            raise ValueError("mode must be 'r' (reader) or 'a' (the one writer)")
        if not brain.digest:
            raise ValueError("the brain has no digest: load it with brains.trained.load_brain")
        if pool < 0:
            raise ValueError(f"pool must be >= 0, got {pool}")
        self.path, self.brain, self.obs, self.mode = Path(path), brain, observer, mode
        # P > 0: entries are the states mean-pooled into P segments (pool_tokens), in a group of their own
        self.pool = pool
        self.group = f"{brain.digest}{POOLED}{pool}" if pool else brain.digest
        self.dtype, self.batch_size = np.dtype(dtype), batch_size
        self.hits = self.misses = 0
        self.mem: OrderedDict[str, tuple[int, torch.Tensor]] = OrderedDict()  # key -> (slot, [m, d] view)
        self.mem_limit = mem_limit
        self.slots = SlotStore(
            pool or brain.num_queries + brain.cfg.max_prompt_tokens,
            lm_width(brain.lm),
            getattr(torch, self.dtype.name),
        )
        self._h5: h5py.File | None = None
        self.index: dict[str, tuple[int, int, int]] = {}  # key -> (part, first row, end row)
        self.unpooled: dict[str, tuple[int, int, int]] = {}  # pool > 0: the brain's unpooled entries, by their key
        self.parts: list = []  # each part's rows: np.memmap (reader) or h5py.Dataset (writer)
        self.legacy = False  # the file holds per-key datasets of this brain (earlier versions)
        self.old_keys = 0  # indexed entries keyed by instr_id alone (before the text digest): never asked for
        self._damaged: list[str] = []  # one line each: parts of this brain's entries that could not be read
        if mode == "a" and self.path.is_dir():
            raise DataError(self.path, None, "a directory, expected an embedding cache file (HDF5)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = open(f"{self.path}.lock", "a+")
        try:
            fcntl.flock(self._lock, (fcntl.LOCK_EX if mode == "a" else fcntl.LOCK_SH) | fcntl.LOCK_NB)
            locked = True
        except BlockingIOError:
            locked = False
        if mode == "a":
            if not locked:
                self._lock.close()
                raise ConfigError(f"{self.path}: the embedding cache is being written by another process")
            self._open_writer()
        elif not locked:
            print(
                f"textdreamer: {self.path} is being written by another process; using an in-memory cache",
                file=sys.stderr,
            )
        elif self.path.is_dir():
            _warn_once(
                self.path,
                "a directory, expected an embedding cache file (HDF5); not read, states are encoded on demand in memory",
            )
        elif self.path.is_file():
            self._open_reader()
        if self._damaged:
            what = "dropped" if mode == "a" else "not read"
            more = f" (and {len(self._damaged) - 1} more)" if len(self._damaged) > 1 else ""
            _warn_once(self.path, f"damaged cache part {self._damaged[0]}{more}; {what}, its states are encoded again")

    def _open_writer(self) -> None:
        """Open the file to append and index it; a file that is not a readable HDF5 cache is moved aside
        to ``{name}.damaged`` (one warning line) and a new one started."""
        try:
            self._h5 = h5py.File(self.path, "a")
            self._read_index()
            return
        except (OSError, KeyError, ValueError) as e:
            if isinstance(e, PermissionError) or not self.path.is_file():
                raise DataError(self.path, None, f"unreadable ({_first_line(e)})") from None
            reason = _first_line(e)
        self._reset()
        aside = self.path.with_name(self.path.name + ".damaged")
        os.replace(self.path, aside)
        _warn_once(
            self.path, f"damaged cache, not a readable HDF5 file ({reason}); moved to {aside.name}, rebuilding it"
        )
        self._h5 = h5py.File(self.path, "a")
        self._read_index()

    def _open_reader(self) -> None:
        """Open the file read-only and index it; a file that is not a readable HDF5 cache is bypassed (one
        warning line): misses are encoded into the in-memory layer."""
        try:
            self._h5 = h5py.File(self.path, "r")
            self._read_index()
        except (OSError, KeyError, ValueError) as e:
            self._reset()
            _warn_once(
                self.path,
                f"damaged cache, not a readable HDF5 file ({_first_line(e)}); not read, states are encoded on demand in memory",
            )

    def _reset(self) -> None:
        """Forget what was indexed and close the file (after a failed open)."""
        self.parts, self.index, self.unpooled, self.legacy, self.old_keys = [], {}, {}, False, 0
        self._damaged = []
        if self._h5 is not None:
            try:
                self._h5.close()
            except Exception:  # (a damaged file may not close cleanly; it is not used again)
                pass
            self._h5 = None

    def _read_index(self) -> None:
        """Index every complete part of this brain; note whether per-key entries exist too. A pooled
        cache also indexes the brain's unpooled entries (``unpooled``): they serve it, pooled on read."""
        group = self._h5.get(self.group)
        if group is not None:
            self.legacy = any(name != PACKED and "#" in name for name in group)  # (older per-key groups: not asked for)
            self._index_parts(group, self.group, self.index, drop_incomplete=self.mode == "a")
        plain = self._h5.get(self.brain.digest) if self.pool else None
        if plain is not None:
            self._index_parts(plain, self.brain.digest, self.unpooled, drop_incomplete=False)

    def _index_parts(self, group: h5py.Group, name: str, index: dict, drop_incomplete: bool) -> None:
        packed = group.get(PACKED)
        for part_name in sorted(packed) if packed is not None else ():
            try:
                part = packed[part_name]
                if "keys" not in part:  # interrupted before its keys: never indexed, the writer drops it
                    if drop_incomplete:
                        del packed[part_name]
                    continue
                self._add_part(part, name, index)
            except (DataError, OSError, KeyError, ValueError) as e:  # damaged: skipped (the writer drops it)
                self._damaged.append(f"{name}/{PACKED}/{part_name} ({_first_line(e)})")
                if drop_incomplete and part_name in packed:
                    del packed[part_name]

    def _add_part(self, part: h5py.Group, name: str | None = None, index: dict | None = None) -> None:
        """Index one packed part under ``{name}/`` (default: this cache's group and index)."""
        name, index = name or self.group, self.index if index is None else index
        try:
            keys = part["keys"].asstr()[()]
            offsets = part["offsets"][()]
            rows = part["rows"]
        except (KeyError, OSError) as e:
            raise DataError(self.path, part.name, f"damaged cache part ({_first_line(e)})") from None
        if len(offsets) != len(keys) + 1 or offsets[-1] != rows.shape[0]:
            raise DataError(self.path, part.name, f"{len(keys)} keys for {len(offsets)} offsets")
        at = rows.id.get_offset() if self.mode == "r" else None
        if at is not None:  # contiguous: map it, the OS page cache is shared by every reader
            try:
                rows = np.memmap(self.path, dtype=rows.dtype, mode="r", offset=at, shape=rows.shape)
            except (OSError, ValueError) as e:  # (a truncated file: the rows lie past its end)
                raise DataError(self.path, part.name, f"rows not in the file ({_first_line(e)})") from None
        ix = len(self.parts)
        self.parts.append(rows)
        prefix = f"{name}/"
        for k, a, b in zip(keys, offsets[:-1].tolist(), offsets[1:].tolist()):
            index[prefix + k] = (ix, a, b)
        old = sum("#" not in k.split("/", 1)[0] for k in keys)
        if old and not self.old_keys:
            print(
                f"textdreamer: {self.path}: entries keyed by instr_id alone (written before 2026-12-21) are not "
                "read; their states are encoded again on demand",
                file=sys.stderr,
            )
        self.old_keys += old

    def repack(self, chunk: int = 4096, progress: bool = True) -> int:
        """Move this brain's per-key entries (the layout of earlier versions) into packed parts, ``chunk``
        entries a part, the keys already packed skipped; the writer only. Returns the entries moved.
        (HDF5 does not give freed space back: ``h5repack`` shrinks the file.)"""
        from tqdm import tqdm

        if self.mode != "a":
            raise ConfigError(f"{self.path}: repack needs the writer (mode 'a')")
        if not self.legacy:
            return 0
        group = self._h5[self.group]
        names = [f"{self.group}/{iid}/{n}" for iid, g in group.items() if iid != PACKED for n in g]
        todo = [k for k in names if k not in self.index]
        for i in tqdm(range(0, len(todo), chunk), desc="cache repack", unit="part", disable=not progress or not todo):
            self._write_part({k: self._h5[k][()] for k in todo[i : i + chunk]})
            self._h5.flush()
        for iid in [iid for iid in group if iid != PACKED]:
            del group[iid]
        self._h5.flush()
        self.legacy = False
        return len(todo)

    def _write_part(self, entries: dict[str, np.ndarray]) -> None:
        """Append ``entries`` ({full key: [m, d] array}) as one part (the writer)."""
        packed = self._h5.require_group(f"{self.group}/{PACKED}")
        # after the newest part (a dropped damaged part leaves a gap: len(packed) could name an existing one)
        part = packed.create_group(f"{max((int(n) for n in packed if n.isdigit()), default=-1) + 1:06d}")
        arrays = list(entries.values())
        offsets = np.zeros(len(arrays) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([len(a) for a in arrays])
        part.create_dataset("rows", data=np.concatenate(arrays).astype(self.dtype))
        part.create_dataset("offsets", data=offsets)
        cut = len(self.group) + 1
        part.create_dataset("keys", data=np.array([k[cut:] for k in entries], dtype=h5py.string_dtype()))
        self._add_part(part)

    def close(self) -> None:
        self.parts, self.index, self.unpooled = [], {}, {}  # (drops the row maps before the file closes)
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None
        if not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __len__(self) -> int:
        """Entries of this brain in the file (not counting the in-memory layer)."""
        if not self.legacy:
            return len(self.index)
        old = {f"{self.group}/{iid}/{name}" for iid, g in self._h5[self.group].items() if iid != PACKED for name in g}
        return len(self.index) + len(old - self.index.keys())

    def _remember(self, key: str, value: torch.Tensor) -> torch.Tensor:
        """Keep ``value`` (storage dtype) in the memory layer; returns the kept copy."""
        if self.mem_limit <= 0 or value.shape[0] > self.slots.rows:  # (an entry longer than a slot: not kept)
            return value
        old = self.mem.pop(key, None)
        if old is not None:
            self.slots.free(old[0])
        while len(self.mem) >= self.mem_limit:
            self.slots.free(self.mem.popitem(last=False)[1][0])
        slot, view = self.slots.put(value)
        self.mem[key] = (slot, view)
        return view

    def _lookup(self, key: str) -> torch.Tensor | None:
        """A float32 copy of the stored entry, or None; the file is read once per key while it stays in
        memory. (A copy: the entry's slot may be reused by the next entry remembered.)"""
        got = self.mem.get(key)
        if got is not None:
            self.mem.move_to_end(key)
            return got[1].to(torch.float32, copy=True)
        at = self.index.get(key)
        if at is not None:
            part, a, b = at
            return torch.from_numpy(np.asarray(self.parts[part][a:b], dtype=np.float32))
        at = self.unpooled.get(self._unpooled_key(key)) if self.unpooled else None
        if at is not None:  # the same state stored unpooled: pooled here, rounded as a stored entry
            part, a, b = at
            rows = torch.from_numpy(np.asarray(self.parts[part][a:b], dtype=np.float32))
            pooled, mask = pool_tokens(rows[None], torch.ones(1, len(rows), dtype=torch.bool), self.pool)
            return self._remember(key, pooled[0][mask[0]].to(self.slots.dtype)).float()
        if self.legacy:
            ds = self._h5.get(key)  # one traversal of the file's groups (``in`` then ``[]`` is two)
            if ds is not None:
                value = torch.from_numpy(ds[()])
                self._remember(key, value)
                return value.float()
        return None

    def _unpooled_key(self, key: str) -> str:
        return self.brain.digest + key[len(self.group) :]

    def _present(self, key: str) -> bool:
        """Whether the key is cached (memory or file, pooled or not), without reading the entry."""
        return (
            key in self.mem
            or key in self.index
            or (bool(self.unpooled) and self._unpooled_key(key) in self.unpooled)
            or (self.legacy and self._h5.get(key) is not None)
        )

    @torch.no_grad()
    def get(self, queries: list[Query]) -> list[torch.Tensor]:
        """Encoder states of each query, [m_i, d_lm] float32 (misses are encoded in batches)."""
        keys = [q.path(self.group) for q in queries]
        out: list[torch.Tensor | None] = [self._lookup(k) for k in keys]
        todo = [i for i, o in enumerate(out) if o is None]
        self.hits += len(queries) - len(todo)
        self.misses += len(todo)
        computed = self._compute([(keys[i], queries[i]) for i in todo])
        return [o if o is not None else computed[keys[i]].float() for i, o in enumerate(out)]

    def get_batch(self, queries: list[Query]) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded encoder states: hidden [B, m, d_lm], mask [B, m]."""
        rows = self.get(queries)
        m = max(r.shape[0] for r in rows)
        hidden = torch.zeros(len(rows), m, rows[0].shape[1])
        mask = torch.zeros(len(rows), m, dtype=torch.long)
        for b, r in enumerate(rows):
            hidden[b, : len(r)] = r
            mask[b, : len(r)] = 1
        return hidden, mask

    @torch.no_grad()
    def _compute(self, items: list[tuple[str, Query]]) -> dict[str, torch.Tensor]:
        """Encode (key, query) pairs not yet cached; store them (the writer in the file, a reader in its
        memory layer). Returns {key: entry} of what was computed, in the storage dtype."""
        items = list(dict(items).items())
        done: dict[str, torch.Tensor] = {}
        was = self.brain.training
        if was:  # Module.train/eval walks every submodule: skip it when the brain is already frozen in eval
            self.brain.eval()
        written: dict[str, np.ndarray] = {}
        for i in range(0, len(items), self.batch_size):
            chunk = items[i : i + self.batch_size]
            inp = self.obs.batch([Sample(q.instruction, q.scan, q.viewpoint, q.heading) for _, q in chunk])
            hidden, mask = self.brain.encode(inp)
            if self.pool:
                hidden, mask = pool_tokens(hidden, mask.bool(), self.pool)
            for (key, _), h, m in zip(chunk, hidden, mask):
                arr = h[m.bool()].cpu().numpy().astype(self.dtype)
                done[key] = torch.from_numpy(arr)  # its own memory: what this call returns
                if self.mode == "a":  # written to the file, not kept: a later hit reads it from there
                    written[key] = arr
                else:
                    self._remember(key, done[key])
        if written:
            self._write_part(written)
            self._h5.flush()
        if was:
            self.brain.train()
        return done

    def fill(
        self, episodes: Iterable[Episode], k_hops: int = 1, path_headings: bool = False, progress: bool = True
    ) -> int:
        """Encode ahead, for each episode, every viewpoint within ``k_hops`` of its path at every heading
        an agent can have there (arrival directions from its neighbours, plus the start heading); with
        ``path_headings`` only the ground-truth path's own (viewpoint, heading) pairs, the states a
        teacher-forced rollout asks for (others are then encoded on demand).
        Returns the number of entries computed (present ones are skipped)."""
        todo: dict[str, Query] = {}

        def want(ep, vp, h):
            q = Query(ep.instr_id, ep.instruction, ep.scan, vp, snap_heading(h))
            key = q.path(self.group)
            if key not in todo and not self._present(key):
                todo[key] = q

        for ep in episodes:
            g = self.obs.root.graph(ep.scan)
            if path_headings:
                for t, vp in enumerate(ep.path):
                    want(ep, vp, move_heading(g, ep.path, t, ep.heading))
                continue
            path_ix = [g.idx(v) for v in ep.path if v in g]
            near = np.where((g.hops[path_ix] <= k_hops).any(0))[0] if path_ix else []
            for j in near:
                vp = g.viewpoints[j]
                heads = {
                    heading_bin(g.heading_elevation(nb, vp)[0]): g.heading_elevation(nb, vp)[0]
                    for nb in g.neighbor_ids(vp)
                }
                if vp == ep.start:
                    heads[heading_bin(ep.heading)] = ep.heading
                for h in heads.values():
                    want(ep, vp, h)
        items = list(todo.items())
        step = self.batch_size * 8
        for i in tqdm(range(0, len(items), step), desc="cache fill", unit="chunk", disable=not progress or not items):
            self._compute(items[i : i + step])
        return len(items)


def brain_cache_writer(
    brain_dir: str | Path,
    root,
    pool: int = 0,
    path: str | Path | None = None,
    features: str | Path | None = None,
) -> EmbeddingCache:
    """The writer of a trained brain's embedding cache (``path``, default ``brain_dir/cache.h5``): the
    brain loaded frozen from ``brain_dir``, observing ``root`` (a DatasetRoot) through ``features``
    (default: the feature file the brain was trained on)."""
    brain, meta = load_brain(brain_dir)
    obs = Observer.for_brain(root, FeatureFile(features or meta["features"]), brain.cfg)
    return EmbeddingCache(path or Path(brain_dir) / "cache.h5", brain, obs, mode="a", pool=pool)
