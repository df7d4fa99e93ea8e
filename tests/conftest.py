"""Shared fixtures. Every test session uses a fresh cache folder (built-in scenes are
generated once per session and shared by all tests)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REFERENCE_DATA = REPO.parent / "shared" / "reference" / "thor_v1_offline_data"


def pytest_configure(config):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if "DITAEVAL_CACHE" not in os.environ:
        os.environ["DITAEVAL_CACHE"] = tempfile.mkdtemp(prefix="ditaeval-test-cache-")


@pytest.fixture(scope="session")
def reference_data() -> Path:
    """The real FloorPlan227 sample beside the repo; tests using it skip when absent."""
    if not (REFERENCE_DATA / "FloorPlan227" / "graph.json").is_file():
        pytest.skip(f"real AI2-THOR sample not found at {REFERENCE_DATA}")
    return REFERENCE_DATA


@pytest.fixture(scope="session")
def cache_dir() -> Path:
    return Path(os.environ["DITAEVAL_CACHE"])
