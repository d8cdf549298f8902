"""Brain quality per target kind (``brain eval``): parsing, scoring by hand, most-frequent, bootstrap, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from atdfixture import one_torch_thread
from textdreamer.brains.inputs import Observer
from textdreamer.brains.labels import collect_labels, labels_path, read_labels
from textdreamer.brains.quality import (
    MostFrequent,
    evaluate_brains,
    fields,
    now_clauses,
    paired_bootstrap,
    pick,
    rank_targets,
    room_of,
    score,
    target_candidates,
    view_caption_text,
)
from textdreamer.brains.trained import load_brain
from textdreamer.cli import main
from textdreamer.config import load_config
from textdreamer.data.features import FeatureFile
from textdreamer.data.root import DatasetRoot
from textdreamer.data.views import GlobalCaptions, ViewText
from textdreamer.train.brain_trainer import train_brain
from textdreamer.train.lm_trainer import pretrain_lm
from tinyroot import make_tiny_root, write_random_features

STATE = "done: walk past the sofa; now: turn left into the kitchen; next landmark: fridge"


def _rec(instr_id, step, target):
    return {"instr_id": instr_id, "step": step, "target": target}


def test_fields_and_rooms():
    assert fields(STATE) == {
        "done": "walk past the sofa",
        "now": "turn left into the kitchen",
        "next landmark": "fridge",
    }
    assert fields("left: a lounge with a sofa; behind: a hallway; left: a bedroom") == {
        "left": "a lounge with a sofa",
        "behind": "a hallway",
    }
    assert fields("a a a a") == {}
    assert room_of("a lounge with a sofa") == "living room" and room_of("a sofa") is None


def test_state_scores_by_hand():
    clauses = ["walk past the sofa", "turn left into the kitchen", "stop by the fridge"]
    rec = _rec("1_0", 3, STATE)
    assert pick("turn left into kitchen", clauses) == 1
    assert pick("", clauses) is None and pick("zebra", clauses) is None
    assert score("state", rec, "now: turn left, kitchen; next landmark: fridge", clauses) == {
        "now": [1.0],
        "landmark": [1.0],
    }
    # the sofa clause shares more words than the kitchen one: a wrong pick; a landmark with extra words is wrong
    assert score("state", rec, "now: walk past the sofa; next landmark: big fridge", clauses) == {
        "now": [0.0],
        "landmark": [0.0],
    }
    assert score("state", rec, "a a a", clauses) == {"now": [0.0], "landmark": [0.0]}


def test_imagination_room_per_direction():
    rec = _rec("1_0", 0, "left: a kitchen with a fridge; ahead: a lounge; behind: a sofa")
    # behind names no room in the label: not scored; ahead is wrong, left is right
    got = score("imagination", rec, "ahead: a bedroom; left: a kitchen with a stove", [])
    assert got == {"room": [1.0, 0.0]}


def _two_episodes() -> list[dict]:
    """Episode a: one step on its first clause, two on its second; episode b: one clause."""
    return [
        _rec("a", 0, "done: nothing yet; now: go up the stairs; next landmark: stairs"),
        _rec("a", 1, "done: go up the stairs; now: enter the bedroom; next landmark: bedroom"),
        _rec("a", 2, "done: go up the stairs; now: enter the bedroom; next landmark: bedroom"),
        _rec("b", 0, "done: nothing yet; now: turn right; next landmark: bedroom"),
    ]


def test_most_frequent_answers():
    train = _two_episodes()
    assert now_clauses(train) == {"a": ["go up the stairs", "enter the bedroom"], "b": ["turn right"]}
    mf = MostFrequent("state", train)
    assert (mf.position, mf.landmark) == (0, "bedroom")  # position 0 twice, position 1 twice: the first seen
    assert mf.text(train[0], ["x", "y"]) == "now: x; next landmark: bedroom"
    from textdreamer.brains.quality import now_positions

    # a sample holding only step 2 of episode a still places it by the whole split's clauses
    assert now_positions([train[2], train[3]], now_clauses(train)).tolist() == [1, 0]
    im = MostFrequent("imagination", [_rec("a", 0, "left: a kitchen; right: a kitchen; ahead: a hall")])
    assert im.room == "kitchen"
    assert im.text(_rec("c", 0, "up: a hall; left: a bedroom"), []) == "up: a kitchen; left: a kitchen"


def test_blind_ceiling_is_each_instructions_most_frequent_now():
    from textdreamer.brains.quality import blind_ceiling

    split = _two_episodes()
    # a: "enter the bedroom" (2 of 3) is what a text for all of a's poses gets right at best; b: its only clause
    assert blind_ceiling(split, split) == {"acc": 0.75, "items": 4}
    assert blind_ceiling(split, split[:1]) == {"acc": 0.0, "items": 1}  # the sample is scored, the split counts


def test_room_blind_ceiling_is_each_prompts_most_frequent_room_per_direction():
    from textdreamer.brains.quality import room_blind_ceiling

    split = [
        _rec("a", 0, "left: a kitchen; right: a hall"),
        _rec("a", 1, "left: a kitchen; right: a bedroom"),
        _rec("a", 2, "left: a bathroom; right: a hall"),
        _rec("a", 3, "ahead: a bathroom"),  # another prompt of the same instruction: its own counts
        _rec("b", 0, "left: a hall; right: a hall"),
    ]
    # a's left/right prompt: kitchen and hall, each 2 of 3 at best; a's ahead and b: all of theirs
    assert room_blind_ceiling(split, split) == {"acc": 0.7778, "items": 9}
    assert room_blind_ceiling(split, split[2:3]) == {"acc": 0.5, "items": 2}


def test_paired_bootstrap():
    out = paired_bootstrap([1, 1, 0, 1], [0, 1, 0, 0])
    assert out["diff"] == 0.5 and out["lo"] <= 0.5 <= out["hi"] and out["lo"] >= 0 and out["items"] == 4
    assert paired_bootstrap([1, 0], [1, 0]) == {"diff": 0.0, "lo": 0.0, "hi": 0.0, "items": 2}
    assert paired_bootstrap([], [])["diff"] is None


@pytest.fixture(scope="module")
def tiny_brains(tmp_path_factory):
    """A tiny root, its LM, and a state brain with its blind twin (a few steps each)."""
    base = tmp_path_factory.mktemp("quality")
    with one_torch_thread():
        root = DatasetRoot(make_tiny_root(base / "root"))
        write_random_features(root, 16)
        for brain in ("state", "imagination"):
            collect_labels(root, "R2R", brain, ["train", "val_seen", "val_unseen"])
        lm = base / "lm"
        pretrain_lm(root, "R2R", load_config("tiny", ["lm.steps=30"]).lm, lm, log=lambda *_: None)
        out = {}
        for name, ov in (("state", []), ("blind", ["brain.zero_visual=true"]), ("imagination", [])):
            cfg = load_config("tiny", ["brain.steps=4", "brain.eval_every=4", *ov]).brain
            kind = "imagination" if name == "imagination" else "state"
            train_brain(kind, root, "R2R", lm, cfg, base / name, log=lambda *_: None)
            out[name] = base / name
    return root, out


def test_labels_score_perfectly_against_themselves(tiny_brains):
    root, _ = tiny_brains
    for kind, key in (("state", "now"), ("imagination", "room")):
        recs = read_labels(labels_path(root, kind, "val_unseen"), "R2R")
        clauses = now_clauses(recs)
        items = [s for r in recs for s in score(kind, r, r["target"], clauses[r["instr_id"]])[key]]
        assert items and all(s == 1.0 for s in items), kind


def test_eval_cli_scores_a_brain_against_its_blind_twin(tiny_brains, tmp_path, capsys):
    root, dirs = tiny_brains
    out = tmp_path / "q.json"
    argv = ["brain", "eval", "--brain", str(dirs["state"]), "--against", str(dirs["blind"]), "--root", str(root.path)]
    with one_torch_thread():
        assert main([*argv, "--dataset", "R2R", "--max-records", "6", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep == json.loads(capsys.readouterr().out)
    assert rep["kind"] == "state" and rep["records"] == 6 and [b["blind"] for b in rep["brains"]] == [False, True]
    assert rep["blind_ceiling"]["now"]["items"] == rep["most_frequent"]["now"]["items"]
    for k in ("now", "landmark"):
        n = rep["most_frequent"][k]["items"]
        assert n == 6 and all(b[k]["items"] == n for b in rep["brains"])
        assert rep["paired"][k]["vs_1"]["items"] == n
        assert all(0 <= b[k]["acc"] <= 1 for b in rep["brains"])
    assert len(rep["examples"]) == 3 and all(len(e["generated"]) == 2 for e in rep["examples"])
    # another record's panorama: the sighted brain's outputs move, the blind twin's (no view input) do not
    sighted, blind = (b["view_change"] for b in rep["brains"])
    assert all(blind[k] < 1e-12 < sighted[k] for k in ("queries", "states"))  # (blind: float64 rounding)
    # each brain writes as many tokens as its labels may have (tiny preset: max_target_tokens 48)
    assert rep["decoding"] == {"no_repeat_ngram": 0, "repetition_penalty": 1.0, "max_new_tokens": [48, 48]}
    told = ["--no-repeat-ngram", "3", "--repetition-penalty", "1.2", "--max-new-tokens", "5"]
    told += ["--out", str(tmp_path / "told.json")]
    with one_torch_thread():
        assert main([*argv, "--dataset", "R2R", "--max-records", "6", *told]) == 0
    assert json.loads((tmp_path / "told.json").read_text())["decoding"] == {
        "no_repeat_ngram": 3,
        "repetition_penalty": 1.2,
        "max_new_tokens": [5, 5],
    }


def test_imagination_eval_scores_the_view_caption_answer(tiny_brains):
    """The imagination report has the copy-the-view-captions answer beside the most frequent one, scored on
    the same directions and paired with the brain; its text is each candidate's view caption."""
    root, dirs = tiny_brains
    with one_torch_thread():
        rep = evaluate_brains([dirs["imagination"]], root, "R2R", "val_seen", max_records=5)
    n = rep["brains"][0]["room"]["items"]
    assert n > 0 and rep["view_caption"]["room"]["items"] == rep["most_frequent"]["room"]["items"] == n
    assert rep["paired"]["room"]["vs_view_caption"]["items"] == n
    rec = read_labels(labels_path(root, "imagination", "val_seen"), "R2R")[0]
    text, g = ViewText(root), root.graph(rec["scan"])
    caps = [
        text.global_caption(rec["scan"], rec["viewpoint"], g.candidate_view(rec["viewpoint"], nb))
        for nb, _ in rec["candidates"]
    ]
    want = "; ".join(f"{d}: {' '.join(c.lower().split()).rstrip('.')}" for (_, d), c in zip(rec["candidates"], caps))
    assert view_caption_text(GlobalCaptions(root), rec) == want


def test_eval_cli_bad_input(tiny_brains, capsys):
    root, dirs = tiny_brains
    base = ["brain", "eval", "--brain", str(dirs["state"]), "--root", str(root.path), "--dataset", "R2R"]
    assert main([*base, "--max-records", "0"]) == 2
    assert "--max-records must be >= 1" in capsys.readouterr().err
    assert main([*base, "--repetition-penalty", "0"]) == 2
    assert "--repetition-penalty > 0" in capsys.readouterr().err
    assert main([*base, "--max-new-tokens", "-1"]) == 2
    assert "--max-new-tokens must be >= 0" in capsys.readouterr().err
    assert main([*base, "--against", str(dirs["imagination"])]) == 2
    assert "must be too" in capsys.readouterr().err


def test_probe_fits_separable_classes_and_runs_on_brains(tiny_brains, tmp_path):
    import torch

    from textdreamer.brains.quality import fit_probe

    g = torch.Generator().manual_seed(0)
    y = torch.arange(60) % 3
    x = torch.randn(60, 4, generator=g) * 0.1 + torch.nn.functional.one_hot(y, 4).float() * 3
    assert torch.equal(fit_probe(x, y, 3)(x), y)
    root, dirs = tiny_brains
    out = tmp_path / "probe.json"
    argv = ["brain", "eval", "--brain", str(dirs["state"]), "--against", str(dirs["blind"]), "--root", str(root.path)]
    with one_torch_thread():
        assert main([*argv, "--dataset", "R2R", "--max-records", "6", "--probe", "12", "--out", str(out)]) == 0
    probe = json.loads(out.read_text())["probe"]
    assert probe["train_records"] == 12 and len(probe["brains"]) == 2
    assert probe["paired"]["vs_1"]["items"] == probe["paired"]["vs_majority"]["items"] == 6


def test_target_candidates_and_ranking_pick_the_least_surprising_text(tiny_brains):
    """--rank: the candidates are each instruction's distinct label texts in step order; the pick is the
    text of the lowest target_nll (the first on ties); a blind twin picks one text per instruction, and
    the eval's ranked rows are scored like generated texts."""
    recs = [_rec("a", 1, "t1"), _rec("a", 0, "t0"), _rec("a", 2, "t1"), _rec("b", 0, "u")]
    assert target_candidates(recs) == {"a": ["t0", "t1"], "b": ["u"]}

    class Prefers:  # a brain that finds the texts ending in "1" more likely; the rest all alike
        training = False

        def eval(self):
            return self

        def train(self, mode=True):
            return self

        def _target_rows(self, texts):  # token ids: one a character
            return [[0] * len(t) for t in texts]

        def target_nll(self, inp):
            import torch

            return torch.tensor([1.0 if t.endswith("1") else 2.0 for t in inp.targets])

    root, dirs = tiny_brains
    obs = Observer(root, FeatureFile(root.feature_file()))
    val = read_labels(labels_path(root, "state", "val_unseen"), "R2R")
    cands = {r["instr_id"]: ["x0", "x1", "y1"] for r in val}
    assert rank_targets(Prefers(), obs, val[:5], cands, batch_size=4) == ["x1"] * 5
    blind, _ = load_brain(dirs["blind"])
    picks = rank_targets(blind, obs, val, target_candidates(val), batch_size=8)
    by_instruction = {}
    for r, t in zip(val, picks):
        assert t in target_candidates(val)[r["instr_id"]]
        by_instruction.setdefault(r["instr_id"], set()).add(t)
    assert all(len(t) == 1 for t in by_instruction.values())  # the blind twin cannot tell the poses apart
    out = Path(dirs["state"]).parent / "ranked.json"
    argv = ["brain", "eval", "--brain", str(dirs["state"]), "--against", str(dirs["blind"]), "--root", str(root.path)]
    with one_torch_thread():
        assert main([*argv, "--dataset", "R2R", "--max-records", "6", "--rank", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    ranked = rep["ranked"]
    assert len(ranked["brains"]) == 2 and ranked["candidates_per_record"] >= 1
    for k in ("now", "landmark"):
        assert all(b[k]["items"] == rep["most_frequent"][k]["items"] for b in ranked["brains"])
        assert ranked["paired"][k]["vs_1"]["items"] == rep["most_frequent"][k]["items"]
