"""DatasetRoot: one object for a dataset root folder (real or SYN), loading lazily and caching.

Layout (DESIGN.md section 1)::

    ROOT/connectivity/scans.txt, {scan}_connectivity.json
    ROOT/annotations/{DATASET}_{split}.json
    ROOT/objects/REVERIE_BBoxes.json
    ROOT/captions/langnav/r2r_blip_DETR_vis2text/{scan}.json.gz
    ROOT/features/{name}.hdf5
    ROOT/labels/{brain}_{split}.jsonl
    ROOT/rooms.json                                  (SYN only: rooms and their viewpoints)

Derived files (features/, labels/, generated annotations such as R4R) are written to ``work`` (the root
itself when it is writable) and read from ``work`` first, then from the root.
"""

from __future__ import annotations

import os
import stat
from functools import cached_property
from pathlib import Path

from ..errors import DataError
from .annotations import Episode, annotation_file, parse_episodes
from .connectivity import ScanGraph, load_scan_graph
from .jsonio import read_json

DEFAULT_REAL_ROOT = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "r2r"


def real_data_root() -> Path | None:
    """The real R2R data root: $TEXTDREAMER_DATA, else ../shared/data/r2r next to the repo; None if absent."""
    env = os.environ.get("TEXTDREAMER_DATA")
    for cand in ([Path(env)] if env else []) + [DEFAULT_REAL_ROOT, Path.cwd().parent / "shared" / "data" / "r2r"]:
        if (cand / "connectivity").is_dir():
            return cand
    return None


def default_work_dir(root: Path) -> Path:
    """Where derived files (features, labels) go: the root itself when writable, else
    ``$TEXTDREAMER_WORK/{root name}`` (default ``./runs/data/{root name}``), e.g. for the read-only real data.
    A folder without its owner-write bit counts as read-only even for a user (root) whom ``os.access`` lets write."""
    if os.access(root, os.W_OK) and root.stat().st_mode & stat.S_IWUSR:
        return root
    return Path(os.environ.get("TEXTDREAMER_WORK", "runs/data")) / root.resolve().name


class DatasetRoot:
    """Lazy, cached access to everything under a dataset root."""

    def __init__(self, path: str | Path, work: str | Path | None = None):
        self.path = Path(path)
        if not self.path.is_dir():
            raise DataError(self.path, None, "dataset root not found")
        if not (self.path / "connectivity").is_dir():
            raise DataError(self.path / "connectivity", None, "missing connectivity/ folder")
        self.work = Path(work) if work else default_work_dir(self.path)
        self._graphs: dict[str, ScanGraph] = {}
        self._episodes: dict[tuple[str, str], list[Episode]] = {}
        self._captions: dict[str, dict] = {}

    def __repr__(self) -> str:
        return f"DatasetRoot({str(self.path)!r})"

    # ---- graphs -------------------------------------------------------------------------------
    @cached_property
    def scans(self) -> list[str]:
        """Scan ids from connectivity/scans.txt, or every *_connectivity.json when it is absent."""
        txt = self.path / "connectivity" / "scans.txt"
        if txt.is_file():
            try:
                text = txt.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as e:
                raise DataError(txt, None, f"unreadable ({type(e).__name__}: {e})") from None
            return [s.strip() for s in text.splitlines() if s.strip()]
        return sorted(
            p.name.replace("_connectivity.json", "") for p in (self.path / "connectivity").glob("*_connectivity.json")
        )

    def graph_file(self, scan: str) -> Path:
        return self.path / "connectivity" / f"{scan}_connectivity.json"

    def graph(self, scan: str) -> ScanGraph:
        """The scan's graph with all-pairs shortest paths, computed once per root object."""
        g = self._graphs.get(scan)
        if g is None:
            f = self.graph_file(scan)
            if not f.exists():  # (a directory there is read, and named as one)
                raise DataError(f, scan, "scan has no connectivity graph")
            g = self._graphs[scan] = load_scan_graph(f, scan)
        return g

    # ---- annotations --------------------------------------------------------------------------
    def annotation_file(self, dataset: str, split: str) -> Path:
        """``annotations/{dataset}_{split}.json`` under ``work`` if it exists there (generated, e.g. R4R),
        else under the root (returned even when absent, so errors name it)."""
        work = annotation_file(self.work, dataset, split)
        return work if work.is_file() else annotation_file(self.path, dataset, split)

    def datasets(self) -> dict[str, list[str]]:
        """{dataset: [splits]} found under the work dir's and the root's annotations/."""
        stems = {p.stem for d in (self.work, self.path) for p in (d / "annotations").glob("*.json")}
        out: dict[str, list[str]] = {}
        for stem in sorted(stems):
            for split in ("val_seen", "val_unseen", "train", "test"):
                if stem.endswith("_" + split):
                    out.setdefault(stem[: -len(split) - 1], []).append(split)
        return out

    def episodes(self, dataset: str, split: str, validate: bool = True) -> list[Episode]:
        """Episodes of a split; with ``validate`` every path viewpoint and step is checked on its graph."""
        key = (dataset, split)
        if key not in self._episodes:
            file = self.annotation_file(dataset, split)
            eps = parse_episodes(read_json(file), file, dataset, split)
            if validate:
                self.validate_episodes(eps, file)
            self._episodes[key] = eps
        return self._episodes[key]

    def validate_episodes(self, episodes: list[Episode], file: Path) -> None:
        seen = set()
        for ep in episodes:
            if ep.path_id in seen:
                continue
            seen.add(ep.path_id)
            if not isinstance(ep.scan, str) or not self.graph_file(ep.scan).exists():
                raise DataError(file, f"path_id {ep.path_id}", f"scan {ep.scan} has no connectivity graph")
            g = self.graph(ep.scan)
            for vp in ep.path:
                if vp not in g:
                    raise DataError(
                        file, f"path_id {ep.path_id}", f"viewpoint {vp} is not an included viewpoint of scan {ep.scan}"
                    )
            for a, b in zip(ep.path[:-1], ep.path[1:]):
                if a != b and not g.is_edge(a, b):
                    raise DataError(file, f"path_id {ep.path_id}", f"step {a} -> {b} is not an edge of scan {ep.scan}")
            if ep.sub_instructions is not None:
                last = -1
                for s in ep.sub_instructions:
                    span = s.get("span") if isinstance(s, dict) else None
                    if not (isinstance(span, list) and len(span) == 2 and last < span[0] <= span[1] < len(ep.path)):
                        raise DataError(file, f"path_id {ep.path_id}.sub_instructions", f"bad span {span}")
                    last = span[0]

    # ---- objects and captions -----------------------------------------------------------------
    @property
    def bboxes_file(self) -> Path:
        return self.path / "objects" / "REVERIE_BBoxes.json"

    @cached_property
    def bboxes(self) -> dict[str, dict]:
        """``"{scan}_{vp}" -> {objId: {name, visible_pos, bbox2d}}`` (empty dict if the file is absent)."""
        if not self.bboxes_file.exists():  # (a directory there is read, and named as one)
            return {}
        data = read_json(self.bboxes_file)
        if not isinstance(data, dict):
            raise DataError(self.bboxes_file, None, "expected an object keyed by '{scan}_{vp}'")
        return data

    @cached_property
    def rooms(self) -> dict[str, dict]:
        """SYN's ``rooms.json``: ``scan -> {floors, rooms, viewpoints: {vp: {room, type, floor}}, doors}``
        (empty dict for a root without it, e.g. real Matterport3D)."""
        file = self.path / "rooms.json"
        data = read_json(file) if file.is_file() else {}
        if not isinstance(data, dict):
            raise DataError(file, None, "expected an object keyed by scan")
        return data

    def captions_file(self, scan: str) -> Path:
        return self.path / "captions" / "langnav" / "r2r_blip_DETR_vis2text" / f"{scan}.json.gz"

    def captions(self, scan: str) -> dict:
        """``{vp: {"0".."35": {"global_cap", "dense_cap": [...]}}}`` for one scan (cached)."""
        if scan not in self._captions:
            self._captions[scan] = read_json(self.captions_file(scan))
        return self._captions[scan]

    # ---- features -----------------------------------------------------------------------------
    def features_dir(self) -> Path:
        """Where new feature files are written."""
        return self.work / "features"

    def labels_dir(self) -> Path:
        """Where brain labels are written and read."""
        return self.work / "labels"

    def feature_files(self) -> list[Path]:
        found = {p.name: p for p in sorted((self.path / "features").glob("*.hdf5"))}
        found.update({p.name: p for p in sorted(self.features_dir().glob("*.hdf5"))})
        return sorted(found.values())

    def feature_file(self, name: str | None = None) -> Path:
        """``features/{name}.hdf5``; with no name, the root's only feature file."""
        if name:
            p = Path(name)
            if not p.suffix:
                cands = [d / f"{name}.hdf5" for d in (self.features_dir(), self.path / "features")]
                p = next((c for c in cands if c.is_file()), cands[0])
            if not p.is_file():
                raise DataError(
                    p, None, "a directory, expected a feature file" if p.is_dir() else "feature file not found"
                )
            return p
        files = self.feature_files()
        if len(files) != 1:
            raise DataError(
                self.features_dir(),
                None,
                f"expected exactly one feature file to default to, found {len(files)}: pass --features NAME",
            )
        return files[0]
