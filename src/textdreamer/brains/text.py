"""Words of the brains' labels: room words, landmark phrases, condensed viewpoint captions.

Condensing a viewpoint (the imagination targets, and the observation text of the API teacher): over
the horizon row (views 12-23) of its per-view captions,

- room = the room word named by the most global captions (ties: the first one seen);
- objects = the dense-caption noun phrases (article, "a blurry photo of" and everything from the first
  relation word on stripped: "a blue bed next to a chair" -> "blue bed"; room words dropped)
  ranked by summed DETR confidence, deduplicated by head noun, the top ``max_objects``; a viewpoint
  without dense captions falls back to its REVERIE object names ranked by box area, then to the
  "with ..." part of its global captions;
- text = "a <room> with a <obj1> and a <obj2>" (or just the objects, or just the room).
"""

from __future__ import annotations

import re
from collections import Counter

from ..data.views import ViewText, object_name
from .directions import DIRECTIONS

# Room words of SYN and of Matterport3D regions (longest first when matched).
ROOM_WORDS = (
    "living room",
    "living area",
    "dining room",
    "dining area",
    "family room",
    "laundry room",
    "utility room",
    "game room",
    "tv room",
    "sitting room",
    "exercise room",
    "hotel room",
    "walk-in closet",
    "entrance",
    "warehouse",
    "bedroom",
    "bathroom",
    "kitchen",
    "hallway",
    "hall",
    "corridor",
    "office",
    "study",
    "library",
    "closet",
    "garage",
    "gym",
    "stairs",
    "staircase",
    "stairway",
    "entryway",
    "foyer",
    "lobby",
    "porch",
    "balcony",
    "patio",
    "terrace",
    "den",
    "lounge",
    "attic",
    "basement",
    "pantry",
    "nursery",
    "spa",
    "restroom",
    "washroom",
)
CANONICAL_ROOM = {
    "lounge": "living room",
    "living area": "living room",
    "family room": "living room",
    "sitting room": "living room",
    "tv room": "living room",
    "foyer": "entryway",
    "entrance": "entryway",
    "lobby": "entryway",
    "hall": "hallway",
    "corridor": "hallway",
    "restroom": "bathroom",
    "washroom": "bathroom",
    "study": "office",
    "utility room": "laundry room",
    "dining area": "dining room",
    "exercise room": "gym",
    "walk-in closet": "closet",
    "hotel room": "bedroom",
}
ATTRIBUTES = {
    "red",
    "blue",
    "green",
    "yellow",
    "white",
    "black",
    "brown",
    "grey",
    "gray",
    "orange",
    "pink",
    "purple",
    "beige",
    "wooden",
    "wood",
    "glass",
    "metal",
    "leather",
    "marble",
    "small",
    "large",
    "big",
    "tall",
    "round",
    "long",
    "striped",
    "silver",
    "golden",
    "dark",
    "light",
}
HORIZON_VIEWS = range(12, 24)  # the elevation-0 row of the 36 views
_ROOM_RE = re.compile(r"\b(" + "|".join(sorted(ROOM_WORDS, key=len, reverse=True)) + r")s?\b")
_NOISE = re.compile(
    r"^(a|an|the)?\s*(blurry |black and white )?(close up|closeup|photo|picture|image|view)( photo)? of\s+"
)
_ARTICLE = re.compile(r"^(a|an|the|two|three|some)\s+")


def words(text: str) -> list[str]:
    """Lower-case alphabetic words."""
    return re.findall(r"[a-z]+", text.lower())


def clean_phrase(text: str) -> str:
    """'A blurry photo of a white fridge.' -> 'white fridge'."""
    t = " ".join(text.lower().strip().rstrip(".").split())
    t = _NOISE.sub("", t)
    return _ARTICLE.sub("", t).strip()


_RELATION = re.compile(
    r"\s+(next to|against|in front of|on top of|in|on|near|by|beside|behind|under|above|"
    r"with|at|sitting|standing|hanging|that|and|of)\s+.*$"
)


def object_phrase(text: str) -> str:
    """The noun phrase of a dense caption: 'a blue bed next to a striped armchair' -> 'blue bed'."""
    return _RELATION.sub("", clean_phrase(text)).strip()


def with_article(phrase: str) -> str:
    """'a sofa', 'an oven', 'stairs' (plurals take none)."""
    if phrase.endswith("s") and not phrase.endswith(("ss", "us", "is")):
        return phrase
    return ("an " if phrase[:1] in "aeiou" else "a ") + phrase


def room_words_in(text: str) -> list[str]:
    """Room words named in a text, in order ('stairs' for staircase/stairway)."""
    out = []
    for m in _ROOM_RE.finditer(text.lower()):
        w = m.group(1)
        out.append("stairs" if w in ("staircase", "stairway") else w)
    return out


def canonical_room(word: str) -> str:
    """One name per room type: 'lounge' -> 'living room', 'foyer' -> 'entryway' ('stairs' already canonical)."""
    return CANONICAL_ROOM.get(word, word)


def is_room_phrase(phrase: str) -> bool:
    return bool(room_words_in(phrase)) and all(
        w in ATTRIBUTES or any(w in r.split() for r in ROOM_WORDS) for w in words(phrase)
    )


class Condenser:
    """Condensed captions of viewpoints (cached per viewpoint)."""

    def __init__(self, views: ViewText, max_objects: int = 2):
        self.views, self.max_objects = views, max_objects
        self._memo: dict[tuple[str, str, int], str] = {}

    def room(self, scan: str, vp: str) -> str | None:
        counts = Counter(
            r for ix in HORIZON_VIEWS for r in dict.fromkeys(room_words_in(self.views.global_caption(scan, vp, ix)))
        )
        return counts.most_common(1)[0][0] if counts else None

    def objects(self, scan: str, vp: str, room: str | None) -> list[str]:
        score: Counter = Counter()
        for ix in HORIZON_VIEWS:
            for d in self.views.dense_captions(scan, vp, ix):
                p = object_phrase(d["caption"])
                if p and not is_room_phrase(p):
                    score[p] += d["confidence"]
        if not score and self.views.root.bboxes_file.is_file() and f"{scan}_{vp}" in self.views.root.bboxes:
            for ix in HORIZON_VIEWS:
                for name, area in self.views.objects(scan, vp, ix):
                    if not is_room_phrase(name):
                        score[clean_phrase(name)] += max(area, 1.0)
        if not score:
            for ix in HORIZON_VIEWS:
                cap = self.views.global_caption(scan, vp, ix).lower()
                if " with " in cap:
                    p = object_phrase(cap.split(" with ", 1)[1])
                    if p and not is_room_phrase(p):
                        score[p] += 1.0
        out, heads = [], set()
        for p, _ in sorted(score.items(), key=lambda kv: (-kv[1], kv[0])):
            head = words(p)[-1] if words(p) else p
            if head in heads or (room and head in room.split()):
                continue
            heads.add(head)
            out.append(p)
            if len(out) == self.max_objects:
                break
        return out

    def describe(self, scan: str, vp: str, max_objects: int | None = None) -> str:
        """'a bedroom with a bed and a lamp' for one viewpoint."""
        k = self.max_objects if max_objects is None else max_objects
        key = (scan, vp, k)
        if key not in self._memo:
            room = self.room(scan, vp)
            objs = self.objects(scan, vp, room)[:k]
            obj_text = " and ".join(with_article(o) for o in objs)
            if room and obj_text:
                text = f"{with_article(room)} with {obj_text}"
            else:
                text = with_article(room) if room else (obj_text or "an unknown place")
            self._memo[key] = text
        return self._memo[key]


def landmark_vocabulary(root) -> set[str]:
    """Landmark phrases: room words plus every object name of the root's REVERIE boxes (lower case)."""
    vocab = set(ROOM_WORDS)
    if root.bboxes_file.is_file():
        for objs in root.bboxes.values():
            for o in objs.values():
                name = object_name(str(o.get("name", ""))).lower()
                if name and len(name) > 2:
                    vocab.add(name)
    return vocab


class LandmarkFinder:
    """Finds the landmark of a sub-instruction: the last vocabulary phrase in it (longest match), with
    one preceding attribute word when there is one ('the red sofa' -> 'red sofa')."""

    def __init__(self, vocab: set[str]):
        singles = sorted(vocab, key=len, reverse=True)
        self._re = re.compile(
            r"\b(?:("
            + "|".join(sorted(ATTRIBUTES))
            + r")\s+)?("
            + "|".join(re.escape(v) for v in singles)
            + r")(?:s|es)?\b"
        )

    def all(self, text: str) -> list[str]:
        out = []
        for m in self._re.finditer(text.lower()):
            out.append(f"{m.group(1)} {m.group(2)}" if m.group(1) else m.group(2))
        return out

    def find(self, text: str) -> str | None:
        found = self.all(text)
        return found[-1] if found else None


# ---- label fields ---------------------------------------------------------------------------------------
_FIELD = re.compile(r"^\s*(done|now|next landmark|" + "|".join(DIRECTIONS) + r")\s*:\s*(.*)$", re.I)


def fields(text: str) -> dict[str, str]:
    """'done: x; now: y; next landmark: z' -> {'done': 'x', 'now': 'y', 'next landmark': 'z'} (first of each)."""
    out: dict[str, str] = {}
    for part in text.split(";"):
        m = _FIELD.match(part)
        if m:
            out.setdefault(m.group(1).lower(), m.group(2).strip().rstrip("."))
    return out


def field_text(text: str, field: str) -> str:
    """The text of one field of a label (``text`` itself when ``field`` is "" or the label has no such field)."""
    return fields(text).get(field, text) if field else text
