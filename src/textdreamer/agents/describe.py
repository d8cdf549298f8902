"""Words a person can check: viewpoints named by what they are, the labels the brains were trained on.

:class:`Describer` (one per dataset root; it caches what it reads):

* :meth:`~Describer.name`: ``"<what> (<id suffix>)"``, e.g. ``kitchen (…7006)``. *What* is SYN's room
  type from ``rooms.json`` (with the room id where the house has several rooms of that type), else the
  room word the viewpoint's captions name most (:meth:`~textdreamer.brains.text.Condenser.room`, real
  Matterport3D has no region labels here), else a short caption of the view facing it from where it is
  seen (without one: its own view at the agent's heading). The suffix is the id's last 4 characters
  (short ids whole), to tell apart two viewpoints of one room.
* :meth:`~Describer.candidates`: ``"left → kitchen (…7006)"`` per candidate.
* :meth:`~Describer.imagination_label`: the imagination brain's target at an observation (the candidates'
  condensed captions, computed as ``labels collect`` does, so it exists anywhere).
* :meth:`~Describer.state_label`: the state brain's target at step k of an episode's ground-truth path,
  read from the collected labels files (None where none was collected).
"""

from __future__ import annotations

from ..brains.directions import heading_bin
from ..brains.labels import CaptionTeacher, episode_labels
from ..brains.text import HORIZON_VIEWS, canonical_room, clean_phrase, object_phrase
from ..data.root import DatasetRoot
from ..data.views import ViewText
from ..errors import DataError

CAPTION_WORDS = 4  # words of a caption used as a name
EMPTY = "(empty)"  # shown for a brain text that generated nothing


def short_id(vp: str) -> str:
    """The last 4 characters of a viewpoint id after an ellipsis (ids of up to 6 characters whole)."""
    return vp if len(vp) <= 6 else "…" + vp[-4:]


def short_caption(caption: str) -> str:
    """'a living room with a couch and a tv' -> 'living room' (at most ``CAPTION_WORDS`` words)."""
    return " ".join((object_phrase(caption) or clean_phrase(caption)).split()[:CAPTION_WORDS]) or "view"


class Describer:
    """Names and labels of one dataset root (see the module docstring)."""

    def __init__(self, root: DatasetRoot):
        self.root = root
        self.views = ViewText(root)
        self.teacher = CaptionTeacher(root, self.views)
        self._labels: dict[tuple[str, str], dict[int, str]] = {}

    def what(self, scan: str, vp: str, seen_from: str | None = None, heading: float = 0.0) -> str:
        """What ``vp`` is: its room type, room word or a short caption (see the module docstring)."""
        info = self.root.rooms.get(scan)
        if info and vp in info["viewpoints"]:
            v = info["viewpoints"][vp]
            same = sum(r["type"] == v["type"] for r in info["rooms"].values())
            return f"{v['type']} {v['room']}" if same > 1 and v["room"] else v["type"]
        try:
            room = self.teacher.condenser.room(scan, vp)
            if room:
                return canonical_room(room)
            if seen_from is not None:
                return short_caption(
                    self.views.global_caption(scan, seen_from, self.root.graph(scan).candidate_view(seen_from, vp))
                )
            return short_caption(self.views.global_caption(scan, vp, HORIZON_VIEWS[heading_bin(heading)]))
        except DataError:  # a root without captions
            return "viewpoint"

    def name(self, scan: str, vp: str | None, seen_from: str | None = None, heading: float = 0.0) -> str:
        """``"kitchen (…7006)"`` (None: ``STOP``)."""
        return "STOP" if vp is None else f"{self.what(scan, vp, seen_from, heading)} ({short_id(vp)})"

    def candidates(self, scan: str, vp: str, cands: list[tuple[str, str]]) -> list[str]:
        """``"left → kitchen (…7006)"`` for each (neighbour, direction word) seen from ``vp``."""
        return [f"{w} → {self.name(scan, nb, seen_from=vp)}" for nb, w in cands]

    def imagination_label(self, scan: str, cands: list[tuple[str, str]]) -> str | None:
        """The imagination target of an observation with these candidates (None: the root has no captions)."""
        try:
            return self.teacher.target(scan, cands)
        except DataError:
            return None

    def state_label(self, dataset: str, instr_id: str, step: int) -> str | None:
        """The collected state target at ``step`` of the episode's ground-truth path (None: not collected)."""
        key = (dataset, instr_id)
        if key not in self._labels:
            self._labels[key] = episode_labels(self.root, dataset, "state", instr_id)
        return self._labels[key].get(step)
