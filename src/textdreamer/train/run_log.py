"""The policy run's event log ``RUN/metrics.jsonl`` (written by the trainer) and its one reader."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import DataError

METRICS_FILE = "metrics.jsonl"


def read_events(run: str | Path) -> list[dict]:
    """Every event of the run's log in order, each with its line number as ``_line``. A missing file or
    a line that is not JSON is a DataError naming the line."""
    path = Path(run) / METRICS_FILE
    if not path.is_file():
        raise DataError(path, None, "no such file (not a policy run directory)")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line) | {"_line": n})
        except json.JSONDecodeError as e:
            raise DataError(path, f"line {n}", f"not JSON ({e.msg})") from None
    return out


def val_records(run: str | Path) -> dict[int, dict[str, dict]]:
    """``{iteration: {split: record}}`` of the run's ``val`` events (a validation repeated at one
    iteration, e.g. after a resume, keeps its last record). A missing file, a line that is not JSON
    or a val record without iteration/split is a DataError naming the line."""
    out: dict[int, dict[str, dict]] = {}
    for rec in read_events(run):
        if rec.get("event") == "val":
            missing = [k for k in ("iteration", "split") if k not in rec]
            if missing:
                raise DataError(
                    Path(run) / METRICS_FILE, f"line {rec['_line']}", f"val record without {', '.join(missing)}"
                )
            out.setdefault(int(rec["iteration"]), {})[rec["split"]] = rec
    return out
