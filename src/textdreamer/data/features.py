"""Per-viewpoint view features in HDF5: dataset ``"{scan}_{vp}"`` -> [36, D] (one row per view).

File attributes: ``name`` (feature name, e.g. ``captions``), ``dim`` (D) and ``source`` (how the features
were made). Files written elsewhere (e.g. a user's CLIP/ViT HDF5 of [36, D]) may lack the attributes;
then ``dim`` is read from the first dataset.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import h5py
import numpy as np

from ..errors import DataError
from .connectivity import NUM_VIEWS


def feature_key(scan: str, vp: str) -> str:
    """The HDF5 dataset name of a viewpoint: ``"{scan}_{vp}"``."""
    return f"{scan}_{vp}"


def root_keys(root) -> list[str]:
    """Feature keys of every included viewpoint (graph node) of a DatasetRoot, in scan order."""
    return [feature_key(scan, vp) for scan in root.scans for vp in root.graph(scan).viewpoints]


def _plain(v):
    """An HDF5 attribute as a plain Python value."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v.item() if isinstance(v, np.generic) else v


class FeatureFile:
    """Reader for one feature file; opens lazily, ``preload()`` loads every key into memory.

    ``get`` returns [36, D] float32 whether or not the file is preloaded. Picklable (the open handle
    is dropped, so data-loader workers reopen the file).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            what = "a directory, expected a feature file" if self.path.is_dir() else "feature file not found"
            raise DataError(self.path, None, what)
        self._h5: h5py.File | None = None
        self._mem: dict[str, np.ndarray] | None = None
        f = self._file()
        self.attrs = {k: _plain(v) for k, v in f.attrs.items()}
        self.name = str(self.attrs.get("name", self.path.stem))
        if "dim" in self.attrs:
            try:
                self.dim = int(self.attrs["dim"])
            except (TypeError, ValueError):
                raise DataError(self.path, "dim", f"attribute is not an integer ({self.attrs['dim']!r})") from None
        else:
            first = next(iter(f.keys()), None)
            if first is None:
                raise DataError(self.path, None, "no datasets and no 'dim' attribute")
            self.dim = int(f[first].shape[-1])

    def _file(self) -> h5py.File:
        if self._h5 is None:
            try:
                self._h5 = h5py.File(self.path, "r")
            except OSError as e:
                raise DataError(self.path, None, f"not a readable HDF5 file ({e})") from None
        return self._h5

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_h5"] = None
        return state

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"FeatureFile({str(self.path)!r}, dim={self.dim})"

    def keys(self) -> list[str]:
        """All dataset names (``"{scan}_{vp}"``)."""
        return list(self._mem) if self._mem is not None else list(self._file().keys())

    def __len__(self) -> int:
        return len(self._mem) if self._mem is not None else len(self._file())

    def __contains__(self, key: str) -> bool:
        return key in (self._mem if self._mem is not None else self._file())

    def get(self, scan: str, vp: str) -> np.ndarray:
        """[36, D] float32 features of the 36 views of viewpoint ``vp``; DataError if absent."""
        key = feature_key(scan, vp)
        if self._mem is not None:
            arr = self._mem.get(key)
            if arr is None:
                raise DataError(self.path, key, "no features for this viewpoint")
            return np.asarray(arr, dtype=np.float32)
        ds = self._file().get(key)
        if ds is None:
            raise DataError(self.path, key, "no features for this viewpoint")
        return self._read(key, ds, np.float32)

    def _read(self, key: str, ds, dtype) -> np.ndarray:
        """One dataset as ``dtype``: a DataError naming the file and key when it cannot be read, holds
        no numbers, or holds NaN or infinite values."""
        try:
            raw = np.asarray(ds[()])
        except (OSError, ValueError, TypeError) as e:
            raise DataError(self.path, key, f"unreadable ({type(e).__name__}: {e})"[:300]) from None
        if raw.dtype.kind not in "fiu":
            raise DataError(self.path, key, f"expected numbers, got dtype {raw.dtype}")
        if raw.dtype.kind == "f" and not np.isfinite(raw).all():
            raise DataError(self.path, key, "holds NaN or infinite values")
        return raw.astype(dtype, copy=False)

    def preload(self) -> dict[str, np.ndarray]:
        """Read every key into memory as float16 [36, D] (then ``get`` reads from memory); returns the dict."""
        if self._mem is None:
            f = self._file()
            self._mem = {k: self._read(k, f[k], np.float16) for k in f.keys()}
            self.close()
        return self._mem

    def validate(self, expected_keys: Iterable[str]) -> None:
        """Every expected key is present with shape [36, dim]; DataError naming the first bad key."""
        f = None if self._mem is not None else self._file()
        for key in expected_keys:
            obj = self._mem.get(key) if f is None else f.get(key)
            if obj is None:
                raise DataError(self.path, key, "missing (an included viewpoint has no features)")
            if tuple(obj.shape) != (NUM_VIEWS, self.dim):
                raise DataError(self.path, key, f"expected shape [{NUM_VIEWS}, {self.dim}], got {list(obj.shape)}")


def write_features(path: str | Path, items: Iterable[tuple[str, np.ndarray]], attrs: dict) -> Path:
    """Write ``key -> [36, D]`` arrays (stored in their own dtype) and file ``attrs`` atomically.

    The file is written as ``{path}.tmp`` and renamed at the end, so an interrupted run never leaves a
    partial feature file. ``attrs`` should hold ``name`` and ``source``; ``dim`` is set from the arrays.
    Returns the path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    dim = attrs.get("dim")
    try:
        with h5py.File(tmp, "w") as f:
            for key, arr in items:
                arr = np.asarray(arr)
                if arr.ndim != 2 or arr.shape[0] != NUM_VIEWS or (dim is not None and arr.shape[1] != dim):
                    raise ValueError(f"{key}: expected [{NUM_VIEWS}, {dim or 'D'}], got {list(arr.shape)}")
                dim = arr.shape[1]
                f.create_dataset(key, data=arr)
            for k, v in attrs.items():
                f.attrs[k] = v
            if dim is not None:
                f.attrs["dim"] = int(dim)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
