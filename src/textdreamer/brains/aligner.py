"""Sub-instruction splitter and monotone landmark aligner: state labels for R2R (no SYN oracle there).

Split (:func:`split_instruction`): sentences end at ``. ! ? ;``; a sentence is cut again at a comma,
``then`` or ``and`` when the next word is a motion verb (``walk``, ``turn``, ``go`` ... see ``VERBS``),
so "past the table and chairs" stays whole while "..., and turn left" starts a new clause; empty
pieces are dropped.

Align (:meth:`Aligner.align`): a Viterbi pass over path steps t = 0..T-1 and clauses k = 0..K-1
chooses a non-decreasing k(t) with k(0) = 0 and k(T-1) = K-1 (clauses may be skipped) maximising

    sum_t [ e(k(t), t) - LAMBDA * d(t / (T-1), [c_{k-1}, c_k]) ] + sum_t r(t) - MU * (skipped clauses)

- landmark evidence e(k, t): a clause names where the move it describes leads, so it is matched
  against the viewpoint reached next, v = path[min(t+1, T-1)]:
  ``ROOM_W * [room(v) is a room the clause names] + OBJECT_W * (idf-weighted share of the clause's
  object words seen in v's horizon captions)``; room(v) = the room word most of v's horizon captions
  name (see :mod:`text`), room words canonicalised (lounge -> living room, foyer -> entryway...).
- room changes r(t): advancing to a later clause at step t earns ``ADVANCE`` when room(path[t]) differs
  from room(path[t-1]) (entering a new room is where sub-instructions usually change); staying on the
  same clause across a room change costs ``ADVANCE``.
- length prior: clause k owns the share [c_{k-1}, c_k] of the instruction's words, step t sits at the
  path fraction t/(T-1), and d is the distance from the point to the interval (0 inside).

The current sub-instruction at step t is k(t). The weights were set by a grid search on SYN train;
:func:`evaluate` measures step accuracy against SYN's oracle alignment on any split.
"""

from __future__ import annotations

import math
import re
from collections import Counter

import numpy as np

from ..data.annotations import Episode
from ..data.root import DatasetRoot
from ..data.views import ViewText
from .text import HORIZON_VIEWS, Condenser, LandmarkFinder, canonical_room, landmark_vocabulary, room_words_in, words

VERBS = {
    "walk",
    "go",
    "turn",
    "take",
    "head",
    "continue",
    "exit",
    "enter",
    "stop",
    "wait",
    "proceed",
    "climb",
    "make",
    "move",
    "pass",
    "veer",
    "follow",
    "keep",
    "descend",
    "ascend",
    "stand",
    "step",
    "leave",
    "cross",
    "bear",
    "travel",
    "approach",
    "stay",
    "come",
    "use",
    "get",
    "pause",
    "face",
    "back",
    "return",
    "straight",
    "immediately",
    "once",
    "when",
    "after",
    "now",
    "finally",
    "next",
}
STOPWORDS = {
    "the",
    "a",
    "an",
    "of",
    "to",
    "and",
    "then",
    "into",
    "in",
    "on",
    "at",
    "by",
    "with",
    "room",
    "your",
    "you",
    "left",
    "right",
    "front",
    "up",
    "down",
    "past",
    "through",
    "toward",
    "towards",
    "from",
}
LAMBDA = 2.0  # weight of the length prior (per step, per unit of path fraction outside the clause's share)
MU = 1.0  # penalty per skipped clause
ROOM_W = 1.0  # evidence of a clause naming the room reached next
OBJECT_W = 0.0  # evidence of a clause's object words seen at the viewpoint reached next
ADVANCE = 1.0  # reward for advancing at a room change (and cost of not advancing there)


def oracle_current(sub_instructions: list[dict], step: int) -> int:
    """Index of the sub-instruction whose span holds ``step`` (the last one starting at or before it)."""
    return max(k for k, s in enumerate(sub_instructions) if s["span"][0] <= step)


def split_instruction(text: str) -> list[tuple[int, int]]:
    """Character spans [(start, end)] of the clauses of an instruction (see the module docstring)."""
    spans = []
    for m in re.finditer(r"[^.!?;]+[.!?;]*", text):
        start, sent = m.start(), m.group(0)
        cuts = [0]
        for c in re.finditer(r"(,\s*(?:and\s+|then\s+)?|\s+(?:and|then)\s+)(?=([A-Za-z]+))", sent):
            if c.group(2).lower() in VERBS and c.start() > cuts[-1]:
                cuts.append(c.start() + (1 if sent[c.start()] == "," else 0))
        cuts.append(len(sent))
        for a, b in zip(cuts[:-1], cuts[1:]):
            piece = sent[a:b]
            lead = len(piece) - len(piece.lstrip(" ,"))
            piece = piece.strip(" ,")
            if re.search(r"[A-Za-z]", piece):
                spans.append((start + a + lead, start + a + lead + len(piece)))
    return spans or [(0, len(text))]


def _stem(w: str) -> str:
    return w[:-1] if len(w) > 3 and w.endswith("s") and not w.endswith("ss") else w


class Aligner:
    """Monotone DP alignment of an instruction's clauses to its path's steps."""

    def __init__(
        self,
        root: DatasetRoot,
        views: ViewText,
        lam: float = LAMBDA,
        mu: float = MU,
        room_w: float = ROOM_W,
        object_w: float = OBJECT_W,
        advance: float = ADVANCE,
    ):
        self.root, self.views = root, views
        self.lam, self.mu, self.room_w, self.object_w, self.advance = lam, mu, room_w, object_w, advance
        self.condenser = Condenser(views)
        vocab = landmark_vocabulary(root)
        self.landmarks = LandmarkFinder(vocab)
        room_tokens = {w for r in room_words_in(" ".join(vocab)) for w in r.split()}
        self.object_words = {_stem(w) for v in vocab for w in words(v)} - STOPWORDS - room_tokens
        self._obs: dict[tuple[str, str], frozenset] = {}
        self._idf: dict[str, dict[str, float]] = {}

    def room(self, scan: str, vp: str) -> str | None:
        """Canonical room word of a viewpoint (from its horizon captions)."""
        r = self.condenser.room(scan, vp)
        return canonical_room(r) if r else None

    def observation(self, scan: str, vp: str) -> frozenset:
        """Stemmed words of the horizon-row captions (global and dense) of a viewpoint."""
        key = (scan, vp)
        if key not in self._obs:
            ws = set()
            for ix in HORIZON_VIEWS:
                ws.update(words(self.views.global_caption(scan, vp, ix)))
                for d in self.views.dense_captions(scan, vp, ix):
                    ws.update(words(d["caption"]))
            self._obs[key] = frozenset(_stem(w) for w in ws)
        return self._obs[key]

    def idf(self, scan: str) -> dict[str, float]:
        """log(N / df) of observation words over the scan's viewpoints."""
        if scan not in self._idf:
            vps = self.root.graph(scan).viewpoints
            df = Counter(w for vp in vps for w in self.observation(scan, vp))
            self._idf[scan] = {w: math.log((len(vps) + 1) / (c + 0.5)) for w, c in df.items()}
        return self._idf[scan]

    def evidence(self, ep: Episode, clauses: list[str]) -> np.ndarray:
        """[K, T] landmark evidence e(k, t) of clause k against the viewpoint reached after step t."""
        T = len(ep.path)
        nxt = [ep.path[min(t + 1, T - 1)] for t in range(T)]
        rooms = [self.room(ep.scan, vp) for vp in nxt]
        e = np.zeros((len(clauses), T))
        idf = self.idf(ep.scan) if self.object_w else {}
        for k, c in enumerate(clauses):
            named = {canonical_room(r) for r in room_words_in(c)}
            e[k] = self.room_w * np.array([r is not None and r in named for r in rooms], dtype=float)
            ow = [w for w in dict.fromkeys(_stem(w) for w in words(c)) if w in self.object_words]
            if self.object_w and ow:
                wts = np.array([idf.get(w, 3.0) for w in ow])
                for t, vp in enumerate(nxt):
                    o = self.observation(ep.scan, vp)
                    e[k, t] += self.object_w * sum(wt for w, wt in zip(ow, wts) if w in o) / wts.sum()
        return e

    def prior(self, clauses: list[str], T: int) -> np.ndarray:
        """[K, T] length-prior penalty d(t/(T-1), [c_{k-1}, c_k]) (0 inside the clause's word share)."""
        n = np.array([max(len(words(c)), 1) for c in clauses], dtype=float)
        c = np.concatenate([[0.0], np.cumsum(n) / n.sum()])
        x = np.arange(T) / max(T - 1, 1)
        lo, hi = c[:-1, None], c[1:, None]
        return np.maximum(lo - x[None], 0) + np.maximum(x[None] - hi, 0)

    def align_clauses(self, ep: Episode, clauses: list[str], use_evidence: bool = True) -> list[int]:
        """k(t) for t = 0..T-1 (non-decreasing, k(0) = 0, k(T-1) = K-1)."""
        K, T = len(clauses), len(ep.path)
        if K == 1 or T == 1:
            return [0] * T
        score = -self.lam * self.prior(clauses, T)
        change = np.zeros(T, dtype=bool)
        if use_evidence:
            score = score + self.evidence(ep, clauses)
            rooms = [self.room(ep.scan, vp) for vp in ep.path]
            change[1:] = [a != b for a, b in zip(rooms[:-1], rooms[1:])]
        f = np.full((T, K), -1e9)
        back = np.zeros((T, K), dtype=int)
        f[0, 0] = score[0, 0]
        for t in range(1, T):
            bonus = self.advance if change[t] else 0.0
            for k in range(K):
                j = np.arange(k + 1)
                prev = f[t - 1, : k + 1] - self.mu * np.maximum(k - j - 1, 0) + np.where(j < k, bonus, -bonus)
                best = int(np.argmax(prev))
                f[t, k], back[t, k] = prev[best] + score[k, t], best
        out = [K - 1]
        for t in range(T - 1, 0, -1):
            out.append(int(back[t, out[-1]]))
        return out[::-1]

    def align(self, ep: Episode) -> tuple[list[str], list[int]]:
        """(clauses, k(t) per path step) of an episode."""
        clauses = [ep.instruction[a:b] for a, b in split_instruction(ep.instruction)]
        return clauses, self.align_clauses(ep, clauses)


def _locate(instruction: str, texts: list[str]) -> list[tuple[int, int]] | None:
    """Character spans of the oracle sub-instructions inside the instruction (None if not substrings)."""
    low, pos, out = instruction.lower(), 0, []
    for s in texts:
        i = low.find(s.lower().strip().rstrip("."), pos)
        if i < 0:
            return None
        out.append((i, i + len(s.strip().rstrip("."))))
        pos = i + 1
    return out


def evaluate(root: DatasetRoot, dataset: str, split: str, max_episodes: int | None = None, **weights) -> dict:
    """Step accuracy of the aligner against SYN's sub-instruction alignment.

    - ``step_acc_oracle_clauses``: DP alignment of the oracle sub-instructions vs their oracle spans;
    - ``step_acc_prior_only``: the same with the landmark evidence switched off (length prior alone);
    - ``step_acc_end_to_end``: splitter + DP, a step counted correct when the predicted clause overlaps
      the oracle's current sub-instruction more than any other (character spans);
    - ``split_exact``: share of instructions whose clauses equal the oracle sub-instructions.
    """
    al = Aligner(root, ViewText(root), **weights)
    eps = [e for e in root.episodes(dataset, split) if e.sub_instructions and e.has_goal][:max_episodes]
    n = ok_o = ok_p = ok_e = exact = 0
    for ep in eps:
        subs = ep.sub_instructions
        truth = [oracle_current(subs, t) for t in range(len(ep.path))]
        texts = [s["text"] for s in subs]
        pred_o = al.align_clauses(ep, texts)
        pred_p = al.align_clauses(ep, texts, use_evidence=False)
        spans = split_instruction(ep.instruction)
        clauses = [ep.instruction[a:b] for a, b in spans]
        pred_e = al.align_clauses(ep, clauses)
        oracle_spans = _locate(ep.instruction, texts)
        exact += [_clause_key(c) for c in clauses] == [_clause_key(c) for c in texts]
        for t in range(len(ep.path)):
            n += 1
            ok_o += pred_o[t] == truth[t]
            ok_p += pred_p[t] == truth[t]
            if oracle_spans is not None:
                a, b = spans[pred_e[t]]
                overlap = [max(0, min(b, y) - max(a, x)) for x, y in oracle_spans]
                ok_e += int(np.argmax(overlap)) == truth[t] and max(overlap) > 0
    return {
        "dataset": dataset,
        "split": split,
        "episodes": len(eps),
        "steps": n,
        "step_acc_oracle_clauses": round(ok_o / max(n, 1), 4),
        "step_acc_prior_only": round(ok_p / max(n, 1), 4),
        "step_acc_end_to_end": round(ok_e / max(n, 1), 4),
        "split_exact": round(exact / max(len(eps), 1), 4),
        "weights": {"lam": al.lam, "mu": al.mu, "room_w": al.room_w, "object_w": al.object_w, "advance": al.advance},
    }


def _clause_key(text: str) -> str:
    return " ".join(words(text))
