"""``greedy``: a landmark-greedy reference agent on per-view captions (no learning, no goal information).

Rule, per step at viewpoint v (after ``t`` moves):

0. At the start, when the instruction opens with a turn ("turn left", "make a u-turn"), only
   candidates on that side (or behind) are considered, if there are any.
1. The instruction's content words (lower case, plural ``s`` stripped, motion/direction/function
   words removed; words right after "exit/leave/out of" are rooms to leave and are dropped) form a
   sequence ``w_0..w_{m-1}``; a pointer ``p`` marks how far the agent believes it has got (0 at start).
2. A candidate direction's text is the global caption and dense captions of its candidate view (the
   view of v closest to the neighbour's direction). Its score is the sum over content words ``w_i``
   with ``i >= p`` that appear in the text of ``1 / (1 + decay * (i - p))`` (nearer words count more).
   Viewpoints already visited are not candidates.
3. Stop when ``t >= min_moves`` and the goal word (the last content word of the last sentence: the
   goal's landmark or room) is in a dense caption of v whose box covers at least ``stop_area`` pixels (the landmark is
   close); or after ``max_moves`` moves; or when every neighbour has been visited.
4. Otherwise move to the best candidate (ties: the smallest turn, then the viewpoint id); when every
   candidate scores zero, keep walking straight ahead (smallest turn). Move the pointer past the
   last word the chosen candidate matched.

Deterministic (no random draws); ``seed`` is accepted for the registry's interface.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from ..data.annotations import Episode
from ..data.root import DatasetRoot
from ..data.views import ViewText
from ..env.graph_env import NavBatchEnv
from ..errors import ConfigError
from .base import Agent, Trajectory
from .registry import register_agent

STOPWORDS = set(
    """
a an the and or then next now after that once you your yourself it its this there here is are be of to in into
on onto at by with from for as so until till when where which way room area side end
walk go head move turn take make continue keep step enter exit leave stop wait reach get pass passing past proceed
cross follow climb descend
left right straight around ahead forward forwards back backwards slightly slight bear veer u-turn u
through across down along up toward towards near front beside between inside outside out over under
first second third last another other one two few all just very small large big
""".split()
)
ALIASES = {
    "staircase": "stairs",
    "stair": "stairs",
    "steps": "stairs",
    "step": "stairs",
    "hall": "hallway",
    "corridor": "hallway",
    "refrigerator": "fridge",
    "couch": "sofa",
    "television": "tv",
    "restroom": "bathroom",
    "lounge": "living",
    "study": "office",
    "foyer": "entryway",
    "entrance": "entryway",
}
LEAVE_WORDS = ("exit", "leave", "out of", "go out", "walk out", "step out")
_WORD = re.compile(r"[a-z]+(?:-[a-z]+)?")


def normalise(word: str) -> str:
    w = ALIASES.get(word, word)
    if len(w) > 3 and w.endswith("s") and not w.endswith("ss"):
        w = w[:-1]
    return ALIASES.get(w, w)


def words(text: str) -> list[str]:
    """Normalised content words of a text, in order."""
    return [normalise(w) for w in _WORD.findall(text.lower()) if w not in STOPWORDS]


def instruction_words(text: str) -> tuple[list[str], set[str]]:
    """(content words to follow, the goal word) of an instruction; the goal word is the last content
    word of the last sentence (as a set, empty when there is none).

    Words naming a room to leave ("exit the kitchen") are dropped: walking towards them goes back.
    """
    low = text.lower()
    for lw in LEAVE_WORDS:
        low = re.sub(rf"\b{lw} (the )?[a-z]+( room)?", " ", low)
    seq = words(low)
    sentences = [s for s in re.split(r"[.!?]", text) if s.strip()]
    last = words(sentences[-1]) if sentences else []
    return seq, set(last[-1:])


def first_turn(text: str) -> str | None:
    """'left', 'right' or 'around' when the instruction's first sentence opens with a turn, else None."""
    text = re.split(r"[.!?]", text, maxsplit=1)[0]
    m = re.match(
        r"\W*(?:\w+\W+){0,3}?(?:turn|go|make a|take a|bear|veer)\s+(?:slightly\s+)?(left|right|around|back)\b",
        text.lower(),
    )
    if m:
        return "around" if m.group(1) in ("around", "back") else m.group(1)
    return "around" if re.match(r"\W*(make a u-turn|turn back)", text.lower()) else None


def turn_ok(turn: str | None, rel_heading: float) -> bool:
    """Whether a candidate at ``rel_heading`` (radians, positive = right) agrees with the opening turn."""
    if turn == "left":
        return rel_heading < -0.35
    if turn == "right":
        return rel_heading > 0.35
    if turn == "around":
        return abs(rel_heading) > 1.9
    return True


@register_agent("greedy")
class GreedyAgent(Agent):
    """Walk towards the candidate view whose captions share the most upcoming instruction words."""

    name = "greedy"

    def __init__(
        self,
        root: DatasetRoot,
        seed: int = 0,
        min_moves: int = 2,
        max_moves: int = 7,
        stop_area: float = 30000.0,
        decay: float = 0.5,
    ):
        if not 0 <= min_moves <= max_moves:
            raise ConfigError(f"agent greedy: need 0 <= min_moves <= max_moves, got {min_moves}, {max_moves}")
        self.root, self.seed = root, int(seed)
        self.min_moves, self.max_moves = int(min_moves), int(max_moves)
        self.stop_area, self.decay = float(stop_area), float(decay)
        self.max_steps = self.max_moves
        self.views = ViewText(root)
        self._text: dict[tuple[str, str, int], set[str]] = {}
        self._near: dict[tuple[str, str], set[str]] = {}

    def view_words(self, scan: str, vp: str, ix: int) -> set[str]:
        """Content words of the global and dense captions of one view (cached)."""
        key = (scan, vp, ix)
        got = self._text.get(key)
        if got is None:
            text = " ".join(
                [self.views.global_caption(scan, vp, ix)]
                + [d["caption"] + " " + d["obj_class"] for d in self.views.dense_captions(scan, vp, ix)]
            )
            got = self._text[key] = set(words(text))
        return got

    def near_words(self, scan: str, vp: str) -> set[str]:
        """Words of dense captions at ``vp`` whose box covers at least ``stop_area`` pixels (close objects)."""
        key = (scan, vp)
        got = self._near.get(key)
        if got is None:
            got = set()
            for ix in range(12, 24):  # level views
                for d in self.views.dense_captions(scan, vp, ix):
                    x1, y1, x2, y2 = d["box"]
                    if (x2 - x1) * (y2 - y1) >= self.stop_area:
                        got |= set(words(d["caption"] + " " + d["obj_class"]))
            self._near[key] = got
        return got

    def score(self, seq: list[str], pointer: int, text: set[str]) -> tuple[float, int]:
        """(score, index of the last matched word) of a candidate text against ``seq[pointer:]``."""
        s, last = 0.0, -1
        for i in range(pointer, len(seq)):
            if seq[i] in text:
                s += 1.0 / (1.0 + self.decay * (i - pointer))
                last = i
        return s, last

    def rollout(self, env: NavBatchEnv, episodes: Sequence[Episode]) -> dict[str, Trajectory]:
        obs = env.reset(episodes)
        plans = {ep.instr_id: instruction_words(ep.instruction) for ep in episodes}
        turns = {ep.instr_id: first_turn(ep.instruction) for ep in episodes}
        pointer = {ep.instr_id: 0 for ep in episodes}
        visited = {ep.instr_id: {ep.start} for ep in episodes}
        while not all(ob.done for ob in obs):
            actions = []
            for ob in obs:
                if ob.done:
                    actions.append(None)
                    continue
                seq, last_words = plans[ob.instr_id]
                if ob.t >= self.min_moves and last_words & self.near_words(ob.scan, ob.viewpoint):
                    actions.append(None)
                    continue
                best, best_key, best_last = None, None, -1
                cands = [c for c in ob.candidates if c.viewpoint not in visited[ob.instr_id]]
                if ob.t == 0 and any(turn_ok(turns[ob.instr_id], c.rel_heading) for c in cands):
                    cands = [c for c in cands if turn_ok(turns[ob.instr_id], c.rel_heading)]
                for c in cands:
                    s, last = self.score(
                        seq, pointer[ob.instr_id], self.view_words(ob.scan, ob.viewpoint, c.view_index)
                    )
                    key = (-s, abs(c.rel_heading), c.viewpoint)
                    if best_key is None or key < best_key:
                        best, best_key, best_last = c, key, last
                if best is None:  # dead end: every neighbour visited
                    actions.append(None)
                    continue
                if best_last >= 0:
                    pointer[ob.instr_id] = best_last + 1
                visited[ob.instr_id].add(best.viewpoint)
                actions.append(best.viewpoint)
            obs = env.step(actions)
        return {ep.instr_id: env.trajectories[ep.instr_id] for ep in episodes}
