"""Shared fixtures: a hand-made tiny dataset root, and the real data root (skipped when absent)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from tinyroot import make_tiny_root  # noqa: E402


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a whole module (``pytestmark = pytest.mark.usefixtures("one_thread")``)."""
    from atdfixture import one_torch_thread

    with one_torch_thread():
        yield


@pytest.fixture
def tiny_root(tmp_path) -> Path:
    """A fresh tiny dataset root (2 scans, R2R + REVERIE annotations, bboxes, captions)."""
    return make_tiny_root(tmp_path / "root")


@pytest.fixture(scope="session")
def real_root() -> Path:
    """The real R2R data ($TEXTDREAMER_DATA or ../shared/data/r2r); skip when it is absent."""
    from textdreamer.data.root import real_data_root

    root = real_data_root()
    if root is None:
        pytest.skip("real data not found: set TEXTDREAMER_DATA or provide ../shared/data/r2r")
    return root
