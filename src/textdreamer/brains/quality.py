"""Brain quality per target kind (``brain eval``): what a brain's generated texts get right.

Teacher-forced token accuracy mostly measures the label's fixed wording ("done:", "a ... with a ...");
the few words that carry information are scored here, one 0/1 score per item, on the brain's greedy
texts (as ``explain`` prints them) for a fixed, seeded sample of a labels split:

- state ``now``: which sub-instruction the brain says the agent executes. The candidates are the
  ``now:`` clauses of the episode's labels in the split (the sub-instructions its path reaches); the
  brain picks the one sharing the most words with its generated ``now:`` clause (Jaccard; nothing
  generated: no pick); correct when that is the label's.
- state ``landmark``: the generated ``next landmark:`` has the label's words.
- imagination ``room``: per direction of the label, the generated item for that direction names the
  label's room (canonical room words, :func:`~textdreamer.brains.text.canonical_room`).

``most_frequent`` answers without looking: the ``now:`` clause at the train labels' most frequent
position in the episode, their most frequent landmark, their most frequent room. A second brain
(``--against``, e.g. the blind twin) is scored on the same items; the difference gets a paired
bootstrap 95% interval.

``blind_ceiling``: state, the share of records whose ``now`` clause is their instruction's most frequent
one over the split's records, the most any brain that ignores its views can score (it reads the split's
labels: a bound to compare with, not an answer); imagination, the share of directions whose room is the
most frequent one of that direction over the split's records of the same prompt (instruction and
candidate directions), :func:`room_blind_ceiling`.

``view_caption`` (imagination, on a root with captions files): per candidate, the caption of the view
toward it, copied (:func:`view_caption_text`): how much a brain adds over reading its views, paired on the
same directions (``vs_view_caption``). A ``brain.view_captions`` brain reads exactly these in its prompt.

Whether a brain looks at all: ``view_change`` (:func:`view_change`), the cosine distance between its
outputs for a record's own panorama and another record's (0 for a blind twin).

``--rank`` scores the brains a second way, without free decoding: per record, the brain's pick among the
distinct label texts of its instruction's records in the split (:func:`target_candidates`) is the one it
gives the highest likelihood per token (lowest :meth:`~textdreamer.brains.brain.Brain.target_nll` over the
text's tokens), then scored as a generated text. Greedy decoding can follow the instruction's most likely
wording while the views move the likelihoods; a blind twin ranks every pose of an instruction alike, so its ranked ``now`` is at most
the blind ceiling.

The texts are what a person reads; the policy reads E_t. ``--probe N`` (state brains) fits a linear
probe (multinomial logistic regression, :func:`fit_probe`) of the now clause's position in its episode
from E_t (mean over the valid states and over the query rows, :func:`probe_features`) on N train
records and scores it on the same sample: whether the states carry where the agent is in the
instruction, next to the majority position and the ``--against`` brains.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from ..data.features import FeatureFile
from ..data.root import DatasetRoot
from ..data.views import GlobalCaptions
from ..errors import ConfigError, DataError
from .align import most_likely_targets
from .directions import DIRECTIONS
from .inputs import Observer, Sample
from .labels import labels_path, read_labels
from .text import canonical_room, fields, room_words_in, words
from .trained import load_brain

KINDS = {"state": ("now", "landmark"), "imagination": ("room",)}


def jaccard(a: str, b: str) -> float:
    """Word-set overlap |A & B| / |A | B| (0 when both are empty)."""
    sa, sb = set(words(a)), set(words(b))
    return len(sa & sb) / len(sa | sb) if sa | sb else 0.0


def room_of(text: str) -> str | None:
    """The first room word of a text, canonical; None without one."""
    rooms = room_words_in(text)
    return canonical_room(rooms[0]) if rooms else None


def now_clauses(records: list[dict]) -> dict[str, list[str]]:
    """Per instr_id, the distinct ``now:`` clauses of its label records, in step order."""
    out: dict[str, list[str]] = {}
    for r in sorted(records, key=lambda r: (r["instr_id"], r["step"])):
        now = fields(r["target"]).get("now")
        clauses = out.setdefault(r["instr_id"], [])
        if now is not None and now not in clauses:
            clauses.append(now)
    return out


def pick(generated: str | None, clauses: list[str]) -> int | None:
    """Index of the clause sharing the most words with ``generated`` (first on ties); None without overlap."""
    if not generated:
        return None
    scores = [jaccard(generated, c) for c in clauses]
    best = int(np.argmax(scores)) if scores else 0
    return best if scores and scores[best] > 0 else None


def _most_frequent_share(seen: list[tuple], scored: list[tuple]) -> dict:
    """{"acc", "items"}: the share of the (key, value) pairs ``scored`` whose value is the most frequent one of
    its key among ``seen``."""
    counts: dict = {}
    for key, value in seen:
        counts.setdefault(key, Counter())[value] += 1
    hits = [float(value == counts[key].most_common(1)[0][0]) for key, value in scored]
    return {"acc": round(float(np.mean(hits)), 4) if hits else 0.0, "items": len(hits)}


def blind_ceiling(records: list[dict], chosen: list[dict]) -> dict:
    """{"acc", "items"}: over ``chosen``, is the ``now`` clause the most frequent one of its instr_id among
    ``records`` (the whole split)? The best a view-blind state brain can do (one text per instruction)."""

    def nows(rs: list[dict]) -> list[tuple]:
        return [(r["instr_id"], now) for r in rs if (now := fields(r["target"]).get("now")) is not None]

    return _most_frequent_share(nows(records), nows(chosen))


def room_blind_ceiling(records: list[dict], chosen: list[dict]) -> dict:
    """{"acc", "items"}: per direction of each label in ``chosen``, is its room the most frequent one of that
    direction among the ``records`` (the whole split) of the same prompt: the instruction and the candidates'
    direction words, all a view-blind imagination brain reads. The best such a brain can do."""

    def rooms(rs: list[dict]) -> list[tuple]:
        out = []
        for r in rs:
            label = fields(r["target"])
            prompt = (r["instr_id"], tuple(d for d in label if d in DIRECTIONS))
            out += [((*prompt, d), room) for d, item in label.items() if d in DIRECTIONS and (room := room_of(item))]
        return out

    return _most_frequent_share(rooms(records), rooms(chosen))


class MostFrequent:
    """The answers of a brain that never looks, from the train labels of its kind."""

    def __init__(self, kind: str, train_records: list[dict]):
        self.kind = kind
        if kind == "state":
            by_episode = now_clauses(train_records)
            positions = Counter(
                by_episode[r["instr_id"]].index(f["now"])
                for r in train_records
                if (f := fields(r["target"])).get("now") in by_episode[r["instr_id"]]
            )
            self.position = positions.most_common(1)[0][0] if positions else 0
            marks = Counter(f.get("next landmark", "") for f in map(fields, (r["target"] for r in train_records)))
            self.landmark = marks.most_common(1)[0][0] if marks else ""
        else:
            rooms = Counter(
                room
                for r in train_records
                for d, item in fields(r["target"]).items()
                if d in DIRECTIONS and (room := room_of(item))
            )
            self.room = rooms.most_common(1)[0][0] if rooms else ""

    def text(self, record: dict, clauses: list[str]) -> str:
        """The text this answer generates for ``record``."""
        if self.kind == "state":
            now = clauses[min(self.position, len(clauses) - 1)] if clauses else ""
            return f"now: {now}; next landmark: {self.landmark}"
        dirs = [d for d in fields(record["target"]) if d in DIRECTIONS]
        return "; ".join(f"{d}: a {self.room}" for d in dirs)


def view_caption_text(captions: GlobalCaptions, record: dict) -> str:
    """The imagination answer that copies, per candidate of ``record``, the caption of the view toward it
    ("left: a kitchen with a stove; ...")."""
    scan, vp = record["scan"], record["viewpoint"]
    return "; ".join(f"{d}: {captions.toward(scan, vp, nb)}" for nb, d in record["candidates"])


def score(kind: str, record: dict, generated: str, clauses: list[str]) -> dict[str, list[float]]:
    """0/1 per item and target kind of one record: {'now': [..], 'landmark': [..]} or {'room': [..]}."""
    label, gen = fields(record["target"]), fields(generated)
    if kind == "state":
        out: dict[str, list[float]] = {"now": [], "landmark": []}
        if "now" in label and label["now"] in clauses:
            out["now"].append(float(pick(gen.get("now"), clauses) == clauses.index(label["now"])))
        if "next landmark" in label:
            out["landmark"].append(float(words(gen.get("next landmark", "")) == words(label["next landmark"])))
        return out
    rooms = []
    for d, item in label.items():
        if d in DIRECTIONS and (want := room_of(item)):
            rooms.append(float(room_of(gen.get(d, "")) == want))
    return {"room": rooms}


def target_candidates(records: list[dict]) -> dict[str, list[str]]:
    """Per instr_id, the distinct target texts of its label records, in step order."""
    out: dict[str, list[str]] = {}
    for r in sorted(records, key=lambda r: (r["instr_id"], r["step"])):
        texts = out.setdefault(r["instr_id"], [])
        if r["target"] not in texts:
            texts.append(r["target"])
    return out


def rank_targets(
    brain,
    obs: Observer,
    chosen: list[dict],
    candidates: dict[str, list[str]],
    batch_size: int = 32,
    progress: bool = False,
) -> list[str]:
    """Per record of ``chosen``, the candidate text of its instr_id the brain finds most likely (lowest
    target cross-entropy per token; the first on ties, :func:`~textdreamer.brains.align.most_likely_targets`)."""
    samples = [Sample(r["instruction"], r["scan"], r["viewpoint"], float(r["heading"])) for r in chosen]
    cands = [candidates[r["instr_id"]] for r in chosen]
    return most_likely_targets(brain, obs, samples, cands, batch_size, progress)


def paired_bootstrap(a: list[float], b: list[float], n: int = 2000, seed: int = 0) -> dict:
    """Mean of a - b over paired items and its 95% percentile interval (``n`` resamples)."""
    x = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    if len(x) == 0:
        return {"diff": None, "lo": None, "hi": None, "items": 0}
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n, len(x)))].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"diff": round(float(x.mean()), 4), "lo": round(float(lo), 4), "hi": round(float(hi), 4), "items": len(x)}


def summarize(scores: list[dict[str, list[float]]], kind: str) -> dict[str, dict]:
    """Per target kind: accuracy over all items and the item count."""
    out = {}
    for k in KINDS[kind]:
        items = [s for rec in scores for s in rec[k]]
        out[k] = {"acc": round(float(np.mean(items)), 4) if items else None, "items": len(items)}
    return out


def flat(scores: list[dict[str, list[float]]], k: str) -> list[float]:
    """All items of target kind ``k``, in record order."""
    return [s for rec in scores for s in rec[k]]


PROBE_CLASSES = 5  # probe targets: the now clause's position in its episode, 4 and later as one class


def fit_probe(x: torch.Tensor, y: torch.Tensor, classes: int, weight_decay: float = 1e-3, steps: int = 100):
    """Multinomial logistic regression (standardised inputs, L2, L-BFGS) of ``y`` [N] on ``x`` [N, F];
    returns ``predict(x) -> [N]`` class ids."""
    mu, sd = x.mean(0), x.std(0).clamp(min=1e-6)
    lin = nn.Linear(x.shape[1], classes)
    nn.init.zeros_(lin.weight), nn.init.zeros_(lin.bias)
    opt = torch.optim.LBFGS(lin.parameters(), max_iter=steps, line_search_fn="strong_wolfe")
    z = (x - mu) / sd

    def closure():
        opt.zero_grad()
        loss = F.cross_entropy(lin(z), y) + weight_decay * lin.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return lambda q: lin((q - mu) / sd).argmax(-1)


@torch.no_grad()
def probe_features(
    brain, obs: Observer, records: list[dict], batch_size: int = 64, progress: bool = False
) -> torch.Tensor:
    """[N, 2 d_lm] what the policy reads of each record's E_t: the mean over its valid states and the
    mean over its query rows."""
    rows = []
    for i in tqdm(range(0, len(records), batch_size), desc="probe states", disable=not progress, leave=False):
        rs = records[i : i + batch_size]
        hidden, mask = brain.encode(
            obs.batch([Sample(r["instruction"], r["scan"], r["viewpoint"], float(r["heading"])) for r in rs])
        )
        rows.append(torch.cat([masked_mean(hidden, mask), hidden[:, : brain.num_queries].mean(1)], 1))
    return torch.cat(rows).float()


def masked_mean(hidden: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[B, d] the mean of hidden [B, m, d] over the valid rows of mask [B, m]."""
    m = mask.to(hidden.dtype)[..., None]
    return (hidden * m).sum(1) / m.sum(1)


@torch.no_grad()
def view_change(
    brain, obs: Observer, samples: list[Sample], batch_size: int = 32, progress: bool = False
) -> dict[str, float]:
    """Does the brain look? Each sample encoded twice: with its own panorama and with the next sample's
    (its instruction, heading and candidates kept); the mean cosine distance (1 - cos) between the two
    Q-Former query outputs ([n, d_lm], per query) and between the two E_t (mean over the valid states).
    0: the brain's outputs do not depend on what it sees (a blind twin's: 0 but for float64 rounding).
    Only the view features move: a ``brain.view_captions`` brain keeps its own candidates' captions (they
    belong to its candidates), so this measures what its Q-Former adds to them."""
    if len(samples) < 2:
        return {"queries": 0.0, "states": 0.0}
    out = {"queries": [], "states": []}
    starts = range(0, len(samples), batch_size)
    for i in tqdm(starts, desc=f"view change {brain.kind}", disable=not progress, leave=False):
        batch = obs.batch(samples[i : i + batch_size])
        if len(batch) < 2:
            break
        swapped = dataclasses.replace(batch, views=batch.views.roll(1, 0))
        pairs = {
            "queries": (brain.queries(batch), brain.queries(swapped)),
            "states": (masked_mean(*brain.encode(batch)), masked_mean(*brain.encode(swapped))),
        }
        for key, (a, b) in pairs.items():  # float64: the tiny distances above rounding
            dist = 1 - F.cosine_similarity(a.double(), b.double(), dim=-1)
            out[key] += dist.reshape(len(batch), -1).mean(1).tolist()
    return {k: float(f"{np.mean(v):.4g}") for k, v in out.items()}  # 4 significant digits: often tiny


def now_positions(records: list[dict], clauses: dict[str, list[str]]) -> torch.Tensor:
    """[N] the position of each state record's now clause among its episode's ``clauses`` (those of the whole
    split, :func:`now_clauses`), capped at PROBE_CLASSES - 1."""
    return torch.tensor(
        [min(clauses[r["instr_id"]].index(fields(r["target"])["now"]), PROBE_CLASSES - 1) for r in records]
    )


def evaluate_brains(
    brain_dirs: list[str | Path],
    root: DatasetRoot,
    dataset: str,
    split: str = "val_unseen",
    max_records: int = 256,
    seed: int = 0,
    batch_size: int = 32,
    features: str | None = None,
    progress: bool = False,
    no_repeat_ngram: int = 0,
    repetition_penalty: float = 1.0,
    probe: int = 0,
    max_new_tokens: int = 0,
    rank: bool = False,
) -> dict:
    """Score the brains in ``brain_dirs`` (one kind; the first is the one compared) on the same seeded
    sample of ``max_records`` label records of ``split``; returns the report ``brain eval`` prints.
    ``probe`` > 0 (state brains): a linear probe of the now clause's position from E_t, fit on that many
    train records, scored on the same sample (what the policy could read off the states). ``max_new_tokens``
    > 0 sets every brain's greedy length (default: each brain's own, ``Brain.generation_tokens``). ``rank``: also
    score each brain's most likely label text of the record's instruction (:func:`rank_targets`)."""
    loaded = [load_brain(d) for d in brain_dirs]
    kind = loaded[0][1]["kind"]
    if any(m["kind"] != kind for _, m in loaded):
        raise ConfigError(f"brain eval: {brain_dirs[0]} is a {kind} brain, the others must be too")
    path = labels_path(root, kind, split)
    records = read_labels(path, dataset)
    train = read_labels(labels_path(root, kind, "train"), dataset)
    if not records or not train:
        raise DataError(path if not records else labels_path(root, kind, "train"), dataset, "no label records")
    clauses = now_clauses(records)
    chosen = [records[i] for i in sorted(np.random.default_rng(seed).permutation(len(records))[:max_records])]
    copy_captions = kind == "imagination" and root.captions_file(chosen[0]["scan"]).is_file()
    obs = Observer(
        root,
        FeatureFile(features and root.feature_file(features) or loaded[0][1]["features"]),
        view_captions=copy_captions or any(b.cfg.view_captions for b, _ in loaded),
    )
    samples = [Sample(r["instruction"], r["scan"], r["viewpoint"], float(r["heading"])) for r in chosen]
    rows, texts = [], []
    for brain_dir, (brain, meta) in zip(brain_dirs, loaded, strict=True):
        gen: list[str] = []
        batches = range(0, len(samples), batch_size)
        for i in tqdm(batches, desc=f"brain eval {Path(brain_dir).name}", disable=not progress, leave=False):
            batch = obs.batch(samples[i : i + batch_size])
            gen += brain.generate(batch, max_new_tokens or None, no_repeat_ngram, repetition_penalty)
        texts.append(gen)
        sc = [score(kind, r, g, clauses[r["instr_id"]]) for r, g in zip(chosen, gen, strict=True)]
        rows.append((str(brain_dir), meta, sc))
    mf = MostFrequent(kind, train)
    mf_scores = [score(kind, r, mf.text(r, clauses[r["instr_id"]]), clauses[r["instr_id"]]) for r in chosen]
    references = {"most_frequent": mf_scores}
    if copy_captions:
        references["view_caption"] = [
            score(kind, r, view_caption_text(obs.captions, r), clauses[r["instr_id"]]) for r in chosen
        ]
    first = rows[0][2]
    report = {
        "kind": kind,
        "dataset": dataset,
        "split": split,
        "records": len(chosen),
        "decoding": {
            "no_repeat_ngram": no_repeat_ngram,
            "repetition_penalty": repetition_penalty,
            "max_new_tokens": [max_new_tokens or b.generation_tokens for b, _ in loaded],
        },
        "brains": [
            {
                "brain": d,
                "digest": m["best"]["digest"],
                "blind": bool(m["config"].get("zero_visual")),
                **summarize(s, kind),
                "view_change": view_change(b, obs, samples, batch_size, progress),
            }
            for (d, m, s), (b, _) in zip(rows, loaded, strict=True)
        ],
        **{name: summarize(sc, kind) for name, sc in references.items()},
        "blind_ceiling": (
            {"now": blind_ceiling(records, chosen)}
            if kind == "state"
            else {"room": room_blind_ceiling(records, chosen)}
        ),
        "paired": {
            k: {
                **{
                    f"vs_{name}": paired_bootstrap(flat(first, k), flat(sc, k), seed=seed)
                    for name, sc in references.items()
                },
                **{
                    f"vs_{i}": paired_bootstrap(flat(first, k), flat(s, k), seed=seed)
                    for i, (_, _, s) in enumerate(rows[1:], 1)
                },
            }
            for k in KINDS[kind]
        },
        "examples": [
            {"instr_id": r["instr_id"], "step": r["step"], "label": r["target"], "generated": [t[j] for t in texts]}
            for j, r in enumerate(chosen[:3])
        ],
    }
    if rank:
        report["ranked"] = _ranked(loaded, obs, chosen, records, clauses, mf_scores, kind, batch_size, seed, progress)
    if probe and kind == "state":
        report["probe"] = _probe(loaded, obs, train, chosen, clauses, probe, seed, progress)
    return report


def _ranked(
    loaded: list,
    obs: Observer,
    chosen: list[dict],
    records: list[dict],
    clauses: dict,
    mf_scores: list,
    kind: str,
    batch_size: int,
    seed: int,
    progress: bool = False,
) -> dict:
    """The ``--rank`` part of the report: each brain's picks among its records' instruction texts, scored
    like generated texts, paired vs the most frequent answer and vs the first brain."""
    candidates = target_candidates(records)
    rows = []
    for brain, _ in loaded:
        picks = rank_targets(brain, obs, chosen, candidates, batch_size, progress)
        rows.append([score(kind, r, t, clauses[r["instr_id"]]) for r, t in zip(chosen, picks, strict=True)])
    first = rows[0]
    return {
        "candidates_per_record": round(float(np.mean([len(candidates[r["instr_id"]]) for r in chosen])), 3),
        "brains": [summarize(sc, kind) for sc in rows],
        "paired": {
            k: {
                "vs_most_frequent": paired_bootstrap(flat(first, k), flat(mf_scores, k), seed=seed),
                **{
                    f"vs_{i}": paired_bootstrap(flat(first, k), flat(sc, k), seed=seed)
                    for i, sc in enumerate(rows[1:], 1)
                },
            }
            for k in KINDS[kind]
        },
    }


def _probe(
    loaded: list,
    obs: Observer,
    train: list[dict],
    chosen: list[dict],
    clauses: dict,
    n: int,
    seed: int,
    progress: bool = False,
) -> dict:
    """Linear probe of the now position from each brain's E_t; accuracy on ``chosen`` (a sample of the split
    whose now clauses are ``clauses``) and paired vs the first."""
    fit = [train[i] for i in sorted(np.random.default_rng(seed).permutation(len(train))[:n])]
    y_fit, y = now_positions(fit, now_clauses(train)), now_positions(chosen, clauses)
    hits = []
    for brain, _ in loaded:
        predict = fit_probe(probe_features(brain, obs, fit, progress=progress), y_fit, PROBE_CLASSES)
        hits.append((predict(probe_features(brain, obs, chosen, progress=progress)) == y).float().tolist())
    majority = (y == torch.bincount(y_fit, minlength=PROBE_CLASSES).argmax()).float().tolist()
    return {
        "target": f"now clause position (0-{PROBE_CLASSES - 1})",
        "train_records": len(fit),
        "majority": round(float(np.mean(majority)), 4),
        "brains": [round(float(np.mean(h)), 4) for h in hits],
        "paired": {
            "vs_majority": paired_bootstrap(hits[0], majority, seed=seed),
            **{f"vs_{i}": paired_bootstrap(hits[0], h, seed=seed) for i, h in enumerate(hits[1:], 1)},
        },
    }
