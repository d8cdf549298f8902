"""R2R-format annotations (R2R, R4R, REVERIE v1/v2, SYN) as flat per-instruction episodes.

instr_id: ``{path_id}_{j}`` for R2R/R4R/SYN; ``{path_id}_{objId}_{j}`` for REVERIE (its ``id`` field
is ``{path_id}_{objId}``). SYN records also carry ``sub_instructions``: one list per instruction of
``{"text", "span": [first_step, last_step]}`` aligning it to path steps.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import DataError
from .jsonio import read_json

DATASETS = ("R2R", "R4R", "REVERIE", "REVERIE_v2", "SYN")
SPLITS = ("train", "val_seen", "val_unseen", "test")


@dataclass
class Episode:
    """One instruction on one path. ``path`` is the annotated path; for test splits only its start."""

    instr_id: str
    scan: str
    path: list[str]
    heading: float
    instruction: str
    path_id: str
    has_goal: bool = True
    obj_id: str | None = None
    sub_instructions: list[dict] | None = None
    extra: dict = field(default_factory=dict)

    @property
    def start(self) -> str:
        return self.path[0]

    @property
    def goal(self) -> str:
        return self.path[-1]


def text_digest(text: str) -> str:
    """sha256 (12 hex) of an instruction's text: part of every key of what is computed from it."""
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def text_key(instr_id: str, text: str) -> str:
    """``{instr_id}#{text digest}``: the key of an instruction's cached encodings. An instr_id alone is not
    one (R4R's ``0_0`` and R2R's ``0_0`` are other instructions; two datasets can share a root's caches)."""
    return f"{instr_id}#{text_digest(text)}"


def annotation_file(root: str | Path, dataset: str, split: str) -> Path:
    return Path(root) / "annotations" / f"{dataset}_{split}.json"


def parse_episodes(data, path: Path, dataset: str, split: str) -> list[Episode]:
    """Flatten R2R-format path records into episodes; DataError names the file and path_id/key."""
    if not isinstance(data, list):
        raise DataError(path, None, "expected a list of path records")
    reverie = dataset.startswith("REVERIE")
    out: list[Episode] = []
    for k, item in enumerate(data):
        if not isinstance(item, dict):
            raise DataError(path, f"[{k}]", "expected an object")
        pid = item.get("id") if reverie else item.get("path_id")
        if pid is None and reverie and "path_id" in item and "objId" in item:
            pid = f"{item['path_id']}_{item['objId']}"
        where = f"path_id {pid}" if pid is not None else f"[{k}]"
        for key in ("scan", "path", "heading", "instructions") + (() if pid is not None else ("path_id",)):
            if key not in item:
                raise DataError(path, f"{where}.{key}", "missing")
        if not isinstance(item["scan"], str):
            raise DataError(path, f"{where}.scan", f"expected a string, got {item['scan']!r}"[:200])
        h = item["heading"]
        if isinstance(h, bool) or not isinstance(h, (int, float)) or not math.isfinite(h):
            raise DataError(path, f"{where}.heading", f"expected a finite number (radians), got {h!r}"[:200])
        if not isinstance(item["path"], list) or not item["path"]:
            raise DataError(path, f"{where}.path", "expected a non-empty list of viewpoints")
        if not isinstance(item["instructions"], list) or not all(isinstance(s, str) for s in item["instructions"]):
            raise DataError(path, f"{where}.instructions", "expected a list of strings")
        subs = item.get("sub_instructions")
        if subs is not None and len(subs) != len(item["instructions"]):
            raise DataError(path, f"{where}.sub_instructions", "expected one list per instruction")
        has_goal = not (split == "test" and len(item["path"]) == 1)
        extra = {
            k2: v
            for k2, v in item.items()
            if k2 not in ("scan", "path", "heading", "instructions", "sub_instructions", "path_id", "id")
        }
        for j, instr in enumerate(item["instructions"]):
            out.append(
                Episode(
                    instr_id=f"{pid}_{j}",
                    scan=item["scan"],
                    path=list(item["path"]),
                    heading=float(item["heading"]),
                    instruction=instr.strip(),
                    path_id=str(pid),
                    has_goal=has_goal,
                    obj_id=str(item["objId"]) if "objId" in item else None,
                    sub_instructions=subs[j] if subs is not None else None,
                    extra=extra,
                )
            )
    return out


def load_episodes(root: str | Path, dataset: str, split: str) -> list[Episode]:
    path = annotation_file(root, dataset, split)
    return parse_episodes(read_json(path), path, dataset, split)
