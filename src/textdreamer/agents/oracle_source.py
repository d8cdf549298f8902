"""Oracle brain states (``policy.brain_serve=oracle``): the frozen LM's encoding of the true label texts.

The upper bound of what SGCA + MCA can inject: instead of a brain's E_t, each step gets

    E_t = T5.encoder(tokens(label text) + </s>)      hidden [B, m, d_lm], mask [B, m]

on the frozen LM the brain directory records (``state.json`` ``lm``, checked against its
``lm_fingerprint``), so the tokens have the brains' width d_lm. No prompt, no query tokens, no views:
only the label text (brains/labels.py), for

* imagination: :meth:`CaptionTeacher.target` of the candidates of the agent's (viewpoint, heading bin):
  ``<direction>: <condensed caption>; ...`` exactly as the imagination labels; defined for any pose.
* state: the label of ground-truth path step :func:`oracle_step` of the episode. On the path that is the
  step of the agent's viewpoint; off the path (sampled training rollouts, greedy evaluation) it is the
  path step whose viewpoint is fewest hops away (ties go to the later step). The text is the record
  ``{dataset}:{instr_id}:{step}`` of the root's ``state_*.jsonl`` labels files (the brain's dataset); a
  step they lack is made by the teacher that wrote them (``oracle`` or ``aligner``; with no file, the
  dataset's default teacher). ``api`` labels are only read, never remade.

Label texts repeat (every off-path pose near one path step, every episode through a viewpoint), so the
encodings are memoised per text in an LRU of at most ``memo_bytes`` (:data:`MEMO_BYTES`).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import torch

from ..brains.backbone import lm_states, load_backbone
from ..brains.directions import candidates, heading_bin, snap_heading
from ..brains.labels import CaptionTeacher, make_teacher, oracle_step, path_items, read_labels
from ..brains.trained import lm_path
from ..data.annotations import Episode
from ..data.jsonio import read_json
from ..data.root import DatasetRoot
from ..data.views import ViewText
from ..errors import ConfigError, DataError
from ..policy.atd import BrainTokens
from .rollout import TEXT_ID

MEMO_BYTES = 1 << 30  # encodings kept per LM (least recently used out first)


class LMTextEncoder:
    """Frozen T5 encoder states of texts, memoised per text (LRU of ``memo_bytes``)."""

    def __init__(self, backbone, memo_bytes: int = MEMO_BYTES):
        self.tokenizer, self.lm = backbone.tokenizer, backbone.lm
        self.dim, self.memo_bytes = backbone.d_model, memo_bytes
        self._memo: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._bytes = 0
        self.hits = self.misses = 0

    @torch.no_grad()
    def _encode(self, texts: list[str]) -> list[torch.Tensor]:
        """Per text its states [L_i, d_lm] (L_i: its tokens, </s> included; no truncation)."""
        enc = self.tokenizer(texts, padding=True, return_tensors="pt")
        dev = next(self.lm.parameters()).device
        ids, mask = enc["input_ids"].to(dev), enc["attention_mask"].to(dev)
        hidden = lm_states(self.lm, mask, input_ids=ids).float().cpu()
        return [hidden[b, : int(n)].clone() for b, n in enumerate(mask.sum(1).tolist())]

    def _put(self, text: str, states: torch.Tensor) -> None:
        self._memo[text] = states
        self._bytes += states.numel() * states.element_size()
        while self._bytes > self.memo_bytes and len(self._memo) > 1:
            _, old = self._memo.popitem(last=False)
            self._bytes -= old.numel() * old.element_size()

    def __call__(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """hidden [B, m, d_lm] float32 (zero-padded), mask [B, m] bool; m = the longest text's tokens."""
        todo = list(dict.fromkeys(t for t in texts if t not in self._memo))
        self.misses += len(todo)
        self.hits += len(texts) - len(todo)
        fresh = dict(zip(todo, self._encode(todo))) if todo else {}
        rows = []
        for t in texts:
            if t in fresh:
                rows.append(fresh[t])
            else:
                self._memo.move_to_end(t)
                rows.append(self._memo[t])
        for t, s in fresh.items():
            self._put(t, s)
        m = max(r.shape[0] for r in rows)
        hidden = torch.zeros(len(rows), m, self.dim)
        mask = torch.zeros(len(rows), m, dtype=torch.bool)
        for b, r in enumerate(rows):
            hidden[b, : r.shape[0]], mask[b, : r.shape[0]] = r, True
        return hidden, mask


class StateTexts:
    """State label texts of (episode, step): read from the labels files, else made by their teacher."""

    def __init__(self, root: DatasetRoot, dataset: str, views: ViewText):
        self.root, self.dataset, self.views = root, dataset, views
        self.files = sorted(root.labels_dir().glob("state_*.jsonl"))
        self.labels: dict[str, str] = {}
        self.teacher_name = None  # the teacher of the first record read (None: the dataset's default)
        for f in self.files:
            for rec in read_labels(f, dataset):
                self.labels[rec["key"]] = rec["target"]
                self.teacher_name = self.teacher_name or rec.get("teacher")
        self._teacher = None
        self._made: dict[str, list[str]] = {}

    def _where(self) -> Path:
        return self.files[0] if self.files else self.root.labels_dir() / "state_*.jsonl"

    def _make(self, ep: Episode, instr_id: str) -> list[str]:
        """Every path step's label of ``ep`` from the teacher (one alignment per episode)."""
        if self.teacher_name == "api":
            raise DataError(self._where(), instr_id, "no state label (api labels are read, not remade: labels collect)")
        if self._teacher is None:
            self._teacher = make_teacher(self.root, self.dataset, "state", self.teacher_name, self.views)
        if self._teacher.name == "oracle" and not ep.sub_instructions:
            raise DataError(self._where(), instr_id, "no state label and no SYN sub_instructions to make one")
        return [text for _, text in self._teacher(path_items(self.dataset, "", [ep], self.root))]

    def __call__(self, ep: Episode, step: int) -> str:
        instr_id = ep.extra.get(TEXT_ID, ep.instr_id)  # a training twin reads its original's labels
        key = f"{self.dataset}:{instr_id}:{step}"
        if key in self.labels:
            return self.labels[key]
        if instr_id not in self._made:
            self._made[instr_id] = self._make(ep, instr_id)
        return self._made[instr_id][step]


class OracleSource:
    """The oracle's tokens for the policy. ``__call__(observations)`` -> (BrainTokens, None).

    Args:
        dirs: {kind: trained brain directory} (``brain_source.brain_dirs``): which brains are replaced,
            the LM each one sits on and the dataset of its labels.
        root: the dataset root the episodes run on.
        memo_bytes: bound of each LM's memo of encodings.
    """

    def __init__(self, dirs: dict[str, str], root: DatasetRoot, memo_bytes: int = MEMO_BYTES):
        self.root, self.kinds = root, tuple(dirs)
        views = ViewText(root)
        self.encoders: dict[str, LMTextEncoder] = {}
        by_lm: dict[str, LMTextEncoder] = {}
        for kind, d in dirs.items():
            meta = read_json(Path(d) / "state.json")
            lm = str(lm_path(d, meta))  # a saved agent's brains name their LM relative to themselves
            if lm not in by_lm:
                backbone = load_backbone(lm)
                if backbone.fingerprint != meta["lm_fingerprint"]:
                    raise DataError(Path(d) / "state.json", "lm_fingerprint", f"the LM at {lm} is not this brain's")
                by_lm[lm] = LMTextEncoder(backbone, memo_bytes)
            self.encoders[kind] = by_lm[lm]
            if kind == "state":
                self.state_texts = StateTexts(root, meta["dataset"], views)
        dims = {e.dim for e in self.encoders.values()}
        if len(dims) > 1:
            raise ConfigError("policy.state_brain and policy.imagination_brain sit on LMs of different widths")
        self.dim = dims.pop() if dims else 0
        self.captions = CaptionTeacher(root, views) if "imagination" in dirs else None
        self._imagined: dict[tuple[str, str, int], str] = {}

    def state_text(self, ob) -> str:
        """The state label of the path step :func:`oracle_step` picks for the observation's viewpoint."""
        ep = ob.episode
        if not ep.has_goal:
            raise ConfigError(f"policy.brain_serve=oracle: episode {ob.instr_id} has no ground-truth path (test split)")
        g = self.root.graph(ob.scan)
        step = oracle_step(g.hops, [g.idx(v) for v in ep.path], g.idx(ob.viewpoint))
        return self.state_texts(ep, step)

    def imagination_text(self, ob) -> str:
        """The imagination label of the observation's (viewpoint, heading bin)."""
        key = (ob.scan, ob.viewpoint, heading_bin(ob.heading))
        if key not in self._imagined:
            cands = candidates(self.root.graph(ob.scan), ob.viewpoint, snap_heading(ob.heading))
            self._imagined[key] = self.captions.target(ob.scan, cands)
        return self._imagined[key]

    def texts(self, observations) -> dict[str, list[str]]:
        """{kind: B label texts} of the replaced brains."""
        make = {"state": self.state_text, "imagination": self.imagination_text}
        return {kind: [make[kind](o) for o in observations] for kind in self.kinds}

    def __call__(self, observations) -> tuple[BrainTokens, None]:
        out = BrainTokens()
        for kind, texts in self.texts(observations).items():
            hidden, mask = self.encoders[kind](texts)
            if kind == "state":
                out.state, out.state_mask = hidden, mask
            else:
                out.imagine, out.imagine_mask = hidden, mask
        return out, None
