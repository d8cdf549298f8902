"""Sub-instruction splitter and monotone landmark aligner: state labels for R2R (no SYN oracle there).

Split (:func:`split_instruction`): sentences end at ``. ! ? ;``; a sentence is cut again at a comma,
``then`` or ``and`` when the next word is a motion verb (``walk``, ``turn``, ``go`` ... see ``VERBS``),
so "past the table and chairs" stays whole while "..., and turn left" starts a new clause. Leading
"and"/"then" are kept inside the clause text; empty pieces are dropped.

Align (:meth:`Aligner.align`): a Viterbi pass over path steps t = 0..T-1 and segments k = 0..K-1
chooses a non-decreasing k(t) with k(0) = 0 and k(T-1) = K-1 (segments may be skipped, i.e. share a
node with the previous one) maximising

    sum_t [ e(k(t), t) - LAMBDA * d(t / (T-1), [c_{k-1}, c_k]) ] - MU * (skipped segments)

- e(k, t): landmark evidence, the idf-weighted share of segment k's landmark words (room words and
  object-name words of the root's vocabulary) that appear in the observation words at step t (all
  captions and object names of the viewpoint's 36 views); idf over the scan's viewpoints.
- the length prior: segment k owns the share [c_{k-1}, c_k] of the instruction's words, step t sits at
  the path fraction t/(T-1), and d is the distance from the point to the interval (0 inside).

The current sub-instruction at step t is k(t). ``LAMBDA`` and ``MU`` were set on SYN train;
:func:`evaluate` measures step accuracy against SYN's oracle alignment.
"""
from __future__ import annotations

import math
import re
from collections import Counter

import numpy as np

from ..data.annotations import Episode
from ..data.root import DatasetRoot
from ..data.views import ViewText
from .text import LandmarkFinder, landmark_vocabulary, words

VERBS = {"walk", "go", "turn", "take", "head", "continue", "exit", "enter", "stop", "wait", "proceed", "climb",
         "make", "move", "pass", "veer", "follow", "keep", "descend", "ascend", "stand", "step", "leave", "cross",
         "bear", "travel", "approach", "wait", "stay", "come", "use", "get", "pause", "face", "back", "return",
         "straight", "immediately", "once", "when", "after", "now", "finally"}
STOPWORDS = {"the", "a", "an", "of", "to", "and", "then", "into", "in", "on", "at", "by", "with", "room", "your",
             "you", "left", "right", "front", "up", "down", "past", "through", "toward", "towards", "from"}
LAMBDA = 4.0  # weight of the length prior (per step, per unit of path fraction outside the segment's share)
MU = 0.5  # penalty per skipped segment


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

    def __init__(self, root: DatasetRoot, views: ViewText, lam: float = LAMBDA, mu: float = MU):
        self.root, self.views, self.lam, self.mu = root, views, lam, mu
        vocab = landmark_vocabulary(root)
        self.landmarks = LandmarkFinder(vocab)
        self.vocab_words = {_stem(w) for v in vocab for w in words(v)} - STOPWORDS
        self._obs: dict[tuple[str, str], frozenset] = {}
        self._idf: dict[str, dict[str, float]] = {}

    def observation(self, scan: str, vp: str) -> frozenset:
        """Stemmed words of every caption and object name of the viewpoint's 36 views."""
        key = (scan, vp)
        if key not in self._obs:
            ws = set()
            has_boxes = self.root.bboxes_file.is_file() and f"{scan}_{vp}" in self.root.bboxes
            for ix in range(36):
                ws.update(words(self.views.global_caption(scan, vp, ix)))
                for d in self.views.dense_captions(scan, vp, ix):
                    ws.update(words(d["caption"]))
                if has_boxes:
                    for name, _ in self.views.objects(scan, vp, ix):
                        ws.update(words(name))
            self._obs[key] = frozenset(_stem(w) for w in ws)
        return self._obs[key]

    def idf(self, scan: str) -> dict[str, float]:
        """log(N / df) of observation words over the scan's viewpoints."""
        if scan not in self._idf:
            vps = self.root.graph(scan).viewpoints
            df = Counter(w for vp in vps for w in self.observation(scan, vp))
            self._idf[scan] = {w: math.log((len(vps) + 1) / (c + 0.5)) for w, c in df.items()}
        return self._idf[scan]

    def landmark_words(self, clause: str) -> list[str]:
        return [w for w in dict.fromkeys(_stem(w) for w in words(clause)) if w in self.vocab_words]

    def evidence(self, ep: Episode, clauses: list[str]) -> np.ndarray:
        """[K, T] landmark evidence e(k, t) in [0, 1]."""
        idf = self.idf(ep.scan)
        obs = [self.observation(ep.scan, vp) for vp in ep.path]
        e = np.zeros((len(clauses), len(ep.path)))
        for k, c in enumerate(clauses):
            lw = self.landmark_words(c)
            wts = np.array([idf.get(w, math.log(len(self.root.graph(ep.scan).viewpoints) + 1)) for w in lw])
            if not lw or wts.sum() <= 0:
                continue
            for t, o in enumerate(obs):
                e[k, t] = sum(wt for w, wt in zip(lw, wts) if w in o) / wts.sum()
        return e

    def prior(self, clauses: list[str], T: int) -> np.ndarray:
        """[K, T] length-prior penalty d(t/(T-1), [c_{k-1}, c_k]) (0 inside the segment's word share)."""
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
        score = (self.evidence(ep, clauses) if use_evidence else 0.0) - self.lam * self.prior(clauses, T)
        neg = -1e9
        f = np.full((T, K), neg)
        back = np.zeros((T, K), dtype=int)
        f[0, 0] = score[0, 0]
        ks = np.arange(K)
        for t in range(1, T):
            for k in range(K):
                prev = f[t - 1, :k + 1] - self.mu * np.maximum(k - ks[:k + 1] - 1, 0)
                j = int(np.argmax(prev))
                f[t, k], back[t, k] = prev[j] + score[k, t], j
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


def evaluate(root: DatasetRoot, dataset: str, split: str, lam: float = LAMBDA, mu: float = MU,
             max_episodes: int | None = None) -> dict:
    """Step accuracy of the aligner against SYN's sub-instruction alignment.

    - ``step_acc_oracle_clauses``: DP alignment of the oracle sub-instructions vs their oracle spans;
    - ``step_acc_prior_only``: the same with the landmark evidence switched off (length prior alone);
    - ``step_acc_end_to_end``: splitter + DP, a step counted correct when the predicted clause overlaps
      the oracle's current sub-instruction more than any other (character spans);
    - ``split_exact``: share of instructions whose clauses equal the oracle sub-instructions.
    """
    from .labels import oracle_current
    al = Aligner(root, ViewText(root), lam, mu)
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
    return {"dataset": dataset, "split": split, "episodes": len(eps), "steps": n,
            "step_acc_oracle_clauses": round(ok_o / max(n, 1), 4), "step_acc_prior_only": round(ok_p / max(n, 1), 4),
            "step_acc_end_to_end": round(ok_e / max(n, 1), 4), "split_exact": round(exact / max(len(eps), 1), 4),
            "lambda": lam, "mu": mu}


def _clause_key(text: str) -> str:
    return " ".join(words(text))
