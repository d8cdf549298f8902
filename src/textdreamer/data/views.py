"""Per-view text: what each of the 36 views of a viewpoint shows, in words.

Two sources, both keyed by (scan, viewpoint, view index 0..35):

- LangNav captions (``captions/langnav/r2r_blip_DETR_vis2text/{scan}.json.gz``): a BLIP global caption
  per view and DETR dense captions ``{obj_class, coordinates "x1 y1 x2 y2", confidence, caption}``.
- REVERIE boxes (``objects/REVERIE_BBoxes.json``): per viewpoint ``{objId: {name, visible_pos, bbox2d}}``;
  ``visible_pos[i]`` is a view index and ``bbox2d[i] = [x, y, w, h]`` the object's box in that view.
  Names use ``#`` for spaces (``kitchen#cabinet`` -> ``kitchen cabinet``).

Used by featurization, the brains' labels and ``explain``. Malformed entries raise DataError naming the
file and the key (``{vp}.{ix}.global_cap``, ``{scan}_{vp}.{objId}.bbox2d``...).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

from ..errors import DataError
from .connectivity import NUM_VIEWS
from .jsonio import read_json
from .root import DatasetRoot


@dataclass
class ViewDescription:
    """Everything known in words about one view."""

    global_caption: str  # BLIP caption of the whole view
    dense_captions: list[dict] = field(default_factory=list)  # [{caption, obj_class, confidence, box}]
    objects: list[tuple[str, float]] = field(default_factory=list)  # [(name, box area in pixels)]


def object_name(raw: str) -> str:
    """REVERIE object name with ``#`` read as a space: ``kitchen#cabinet`` -> ``kitchen cabinet``."""
    return " ".join(raw.replace("#", " ").split())


class ViewText:
    """Per-view captions and objects of a dataset root.

    Args:
        root: the dataset root.
        cache_scans: how many scans' caption files to keep parsed in memory (least recently used out).
    """

    def __init__(self, root: DatasetRoot, cache_scans: int = 4):
        self.root = root
        self.cache_scans = cache_scans
        self._captions: OrderedDict[str, dict] = OrderedDict()
        self._objects: dict[str, list[list[tuple[str, float]]]] = {}

    # ---- captions -----------------------------------------------------------------------------
    def scan_captions(self, scan: str) -> dict:
        """The parsed captions file of a scan ``{vp: {"0".."35": {...}}}`` (LRU-cached)."""
        if scan in self._captions:
            self._captions.move_to_end(scan)
            return self._captions[scan]
        path = self.root.captions_file(scan)
        if not path.exists():  # (a directory there is read, and named as one)
            raise DataError(path, scan, "captions file not found")
        data = read_json(path)
        if not isinstance(data, dict):
            raise DataError(path, None, "expected an object keyed by viewpoint")
        self._captions[scan] = data
        while len(self._captions) > self.cache_scans:
            self._captions.popitem(last=False)
        return data

    def _view_entry(self, scan: str, vp: str, ix: int) -> dict:
        views = self.scan_captions(scan).get(vp)
        path = self.root.captions_file(scan)
        if not isinstance(views, dict):
            raise DataError(path, vp, "viewpoint has no captions")
        entry = views.get(str(ix))
        if not isinstance(entry, dict):
            raise DataError(path, f"{vp}.{ix}", "view has no captions")
        return entry

    def global_caption(self, scan: str, vp: str, ix: int) -> str:
        """The BLIP caption of view ``ix`` of viewpoint ``vp``."""
        cap = self._view_entry(scan, vp, ix).get("global_cap")
        if not isinstance(cap, str):
            raise DataError(self.root.captions_file(scan), f"{vp}.{ix}.global_cap", "missing or not a string")
        return cap

    def dense_captions(self, scan: str, vp: str, ix: int) -> list[dict]:
        """DETR dense captions of a view: ``[{caption: str, obj_class: str, confidence: float,
        box: [x1, y1, x2, y2] pixels}]``, in file order."""
        raw = self._view_entry(scan, vp, ix).get("dense_cap", [])
        where = f"{vp}.{ix}.dense_cap"
        if not isinstance(raw, list):
            raise DataError(self.root.captions_file(scan), where, "expected a list")
        out = []
        for k, d in enumerate(raw):
            try:
                box = [float(x) for x in str(d.get("coordinates", "")).split()]
                item = {
                    "caption": d["caption"],
                    "obj_class": str(d.get("obj_class", "")),
                    "confidence": float(d["confidence"]),
                    "box": box,
                }
                if not isinstance(item["caption"], str) or len(box) != 4:
                    raise ValueError
            except (AttributeError, KeyError, TypeError, ValueError):
                raise DataError(
                    self.root.captions_file(scan),
                    f"{where}[{k}]",
                    "expected {caption, obj_class, confidence, coordinates 'x1 y1 x2 y2'}",
                ) from None
            out.append(item)
        return out

    # ---- objects ------------------------------------------------------------------------------
    def viewpoint_objects(self, scan: str, vp: str) -> list[list[tuple[str, float]]]:
        """Per view (36 lists) the visible objects ``(name, area)`` with area = w * h of the box (cached)."""
        key = f"{scan}_{vp}"
        got = self._objects.get(key)
        if got is not None:
            return got
        file = self.root.bboxes_file
        entry = self.root.bboxes.get(key)
        if not isinstance(entry, dict):
            raise DataError(file, key, "viewpoint has no object entry" if entry is None else "expected an object")
        views: list[list[tuple[str, float]]] = [[] for _ in range(NUM_VIEWS)]
        for obj_id, obj in entry.items():
            where = f"{key}.{obj_id}"
            if not isinstance(obj, dict) or not isinstance(obj.get("name"), str):
                raise DataError(file, f"{where}.name", "missing or not a string")
            pos, boxes = obj.get("visible_pos"), obj.get("bbox2d")
            if not isinstance(pos, list) or not isinstance(boxes, list) or len(pos) != len(boxes):
                raise DataError(file, where, "expected visible_pos and bbox2d lists of equal length")
            name = object_name(obj["name"])
            for ix, box in zip(pos, boxes):
                if not (isinstance(ix, int) and 0 <= ix < NUM_VIEWS):
                    raise DataError(file, f"{where}.visible_pos", f"bad view index {ix!r}")
                if not (
                    isinstance(box, list)
                    and len(box) == 4
                    and all(isinstance(x, (int, float)) and math.isfinite(x) for x in box)
                ):
                    raise DataError(file, f"{where}.bbox2d", f"expected [x, y, w, h], got {box!r}")
                views[ix].append((name, float(box[2]) * float(box[3])))
        self._objects[key] = views
        return views

    def objects(self, scan: str, vp: str, ix: int) -> list[tuple[str, float]]:
        """Objects visible in view ``ix``: ``[(name, box area in pixels)]`` (REVERIE boxes)."""
        return list(self.viewpoint_objects(scan, vp)[ix])

    def view(self, scan: str, vp: str, ix: int) -> ViewDescription:
        """Global caption, dense captions and objects of one view."""
        return ViewDescription(
            self.global_caption(scan, vp, ix), self.dense_captions(scan, vp, ix), self.objects(scan, vp, ix)
        )


class GlobalCaptions:
    """The BLIP caption of every view, lower case, without its closing period ('a kitchen with a stove'):
    each scan's captions file is read once and only its global captions are kept (a few MB for R2R's 90
    scans, where the parsed files with their dense captions hold far more)."""

    def __init__(self, root: DatasetRoot):
        self.root, self.text = root, ViewText(root, cache_scans=1)
        self._scans: dict[str, dict[str, list[str]]] = {}  # scan -> vp -> its 36 captions

    def __call__(self, scan: str, vp: str, ix: int) -> str:
        """The caption of view ``ix`` (0..35) of ``vp``; DataError naming the file and key when absent."""
        views = self._scans.get(scan)
        if views is None:
            text = self.text
            views = self._scans[scan] = {
                v: [" ".join(text.global_caption(scan, v, i).lower().split()).rstrip(".") for i in range(NUM_VIEWS)]
                for v in text.scan_captions(scan)
            }
        if vp not in views:  # the reader's one-line DataError naming the file and the viewpoint
            self.text.global_caption(scan, vp, ix)
        return views[vp][ix]

    def toward(self, scan: str, vp: str, neighbour: str) -> str:
        """The caption of the view of ``vp`` that looks toward its neighbour ``neighbour``."""
        return self(scan, vp, self.root.graph(scan).candidate_view(vp, neighbour))
