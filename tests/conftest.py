"""Shared fixtures. Every test session uses a fresh cache folder (built-in scenes are
generated once per session and shared by all tests)."""

from __future__ import annotations

import gzip
import os
import tempfile
from pathlib import Path

import pytest

FIXTURE = Path(__file__).resolve().parent / "data" / "thor_v1_offline_data"


def pytest_configure(config):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if "DITAEVAL_CACHE" not in os.environ:
        os.environ["DITAEVAL_CACHE"] = tempfile.mkdtemp(prefix="ditaeval-test-cache-")


@pytest.fixture(scope="session")
def reference_data(tmp_path_factory) -> Path:
    """The real FloorPlan227 sample (tests/data, see its README), unpacked once per session.

    Returns a ``thor_v1_offline_data`` folder holding ``FloorPlan227/*.json``."""
    root = tmp_path_factory.mktemp("reference") / FIXTURE.name
    packed = sorted(FIXTURE.glob("*/*.json.gz"))
    assert packed, f"test fixture missing under {FIXTURE}"
    for source in packed:
        target = root / source.parent.name / source.name.removesuffix(".gz")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(gzip.decompress(source.read_bytes()))
    return root


@pytest.fixture(scope="session")
def cache_dir() -> Path:
    return Path(os.environ["DITAEVAL_CACHE"])
