"""Strict JSON reading: a truncated or malformed file becomes a one-line DataError."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

from ..errors import DataError


def read_json(path: str | Path):
    """Read a JSON (or .json.gz) file; raise DataError naming the file and position on failure."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, None, "a directory, expected a file" if path.is_dir() else "file not found")
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rt", encoding="utf-8") as f:
                return json.load(f)
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DataError(path, f"line {e.lineno} column {e.colno}", f"malformed or truncated JSON ({e.msg})") from None
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise DataError(path, None, f"unreadable ({type(e).__name__}: {e})") from None


def write_json_atomic(path: str | Path, obj, indent: int | None = None) -> None:
    """Write JSON through a temporary file and rename, so a crash never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=indent)
    tmp.replace(path)
