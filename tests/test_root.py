"""Dataset-root loaders on the tiny hand-made root and on the real data."""

import json

import numpy as np
import pytest

from textdreamer.data.connectivity import nearest_view
from textdreamer.data.root import DatasetRoot
from textdreamer.errors import DataError


def test_tiny_graph(tiny_root):
    root = DatasetRoot(tiny_root)
    g = root.graph("scanA")
    assert g.num_nodes == 6 and "aX" not in g and g.num_edges == 7
    assert g.distance("a0", "a5") == pytest.approx(6.0)
    assert g.shortest_path("a0", "a2") == ["a0", "a1", "a2"]
    assert g.hops[g.idx("a0"), g.idx("a5")] == 3
    h, e = g.heading_elevation("a0", "a1")  # +x is heading 90deg in MatterSim
    assert h == pytest.approx(np.pi / 2) and e == pytest.approx(0.0)
    assert g.candidate_view("a0", "a1") == 12 + 3
    assert g.candidate_view("a0", "a3") == 12  # +y is heading 0
    gb = root.graph("scanB")
    assert gb.candidate_view("b1", "b2") == 24  # 26.6deg up: the upward row (30deg) is closer
    assert nearest_view(0.0, np.pi / 3) == 24


def test_episodes(tiny_root):
    root = DatasetRoot(tiny_root)
    eps = root.episodes("R2R", "val_unseen")
    assert [e.instr_id for e in eps] == ["4_0", "4_1", "5_0"]
    assert root.episodes("R2R", "test")[0].has_goal is False
    rev = root.episodes("REVERIE", "val_unseen")
    assert rev[0].instr_id.count("_") == 2 and rev[0].obj_id is not None


def test_non_edge_step_rejected(tiny_root):
    f = tiny_root / "annotations" / "R2R_val_seen.json"
    data = json.loads(f.read_text())
    data[0]["path"] = ["a3", "a5"]
    f.write_text(json.dumps(data))
    with pytest.raises(DataError, match=r"R2R_val_seen.json: path_id 3: step a3 -> a5 is not an edge"):
        DatasetRoot(tiny_root).episodes("R2R", "val_seen")


def test_truncated_json(tiny_root):
    f = tiny_root / "annotations" / "R2R_val_seen.json"
    f.write_text(f.read_text()[:40])
    with pytest.raises(DataError, match="malformed or truncated JSON"):
        DatasetRoot(tiny_root).episodes("R2R", "val_seen")


def test_real_graphs(real_root):
    root = DatasetRoot(real_root)
    nodes = sum(root.graph(s).num_nodes for s in root.scans)
    assert len(root.scans) == 90 and nodes == 10567
    assert len(root.episodes("R2R", "val_unseen")) == 2349
    assert len(root.episodes("R2R", "train")) == 14039
