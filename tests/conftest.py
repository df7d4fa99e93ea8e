"""Shared fixtures. Every test process (each pytest-xdist worker) uses a fresh private cache
folder (built-in scenes are generated once in it and shared by its tests), never the user's
``$DITAEVAL_CACHE``; ``DITAEVAL_TEST_CACHE=DIR`` names a folder to keep between sessions,
``DIR/<worker>`` for each worker (the fixtures write per-process copies of a scene, which a
shared cache would take for changed files)."""

from __future__ import annotations

import gzip
import os
import shutil
import tempfile
from pathlib import Path

import pytest

FIXTURE = Path(__file__).resolve().parent / "data" / "thor_v1_offline_data"


def pytest_configure(config):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    kept = os.environ.get("DITAEVAL_TEST_CACHE")
    if kept and os.environ.get("PYTEST_XDIST_WORKER"):
        kept = os.path.join(kept, os.environ["PYTEST_XDIST_WORKER"])
    os.environ["DITAEVAL_CACHE"] = kept or tempfile.mkdtemp(prefix="ditaeval-test-cache-")
    config.private_cache = None if kept else os.environ["DITAEVAL_CACHE"]


def pytest_unconfigure(config):
    private = getattr(config, "private_cache", None)
    if private:  # the session's scenes: a few hundred MB that nothing else reads
        shutil.rmtree(private, ignore_errors=True)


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


# -- the tiny world of the ablation tests -------------------------------------------------------
# The world: the real FloorPlan227 (test split) and a copy of it named FloorPlan231 (val
# split), each with seeded random frame features. The checkpoints: randomly initialised
# small networks saved through the agents' checkpoint API; the judge's output bias leans to
# "stop", so the fusion threshold changes behaviour (p_d + p_lambda is about 1.1-1.2).
EMBED, FRAME, HIDDEN = 16, 8, 32
FILES = ("graph.json", "grid.json", "objects_bb.json", "visible_object_map.json")


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory, reference_data):
    import h5py
    import numpy as np

    from ditaeval.world.offline import parse_scene

    root = tmp_path_factory.mktemp("data")
    keys = parse_scene(reference_data / "FloorPlan227").state_keys
    for number, name in enumerate(("FloorPlan227", "FloorPlan231")):
        folder = root / name
        folder.mkdir()
        for file in FILES:
            (folder / file).symlink_to(reference_data / "FloorPlan227" / file)
        rng = np.random.default_rng(number)
        with h5py.File(folder / "frame_features.hdf5", "w") as handle:
            for key in keys:
                handle[key] = rng.random(FRAME, dtype=np.float32)
    return root


@pytest.fixture(scope="session")
def tiny_checkpoints(tmp_path_factory):
    import numpy as np
    import torch

    from ditaeval.agents.judge.checkpoint import save_judge
    from ditaeval.agents.judge.network import Judge, JudgeConfig
    from ditaeval.agents.mjolnir.checkpoint import save_policy
    from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO
    from ditaeval.agents.mjolnir.relations import RelationPrior
    from ditaeval.world.classes import NUM_CLASSES

    folder = tmp_path_factory.mktemp("checkpoints")
    torch.manual_seed(0)
    embeddings = np.random.default_rng(0).standard_normal((NUM_CLASSES, EMBED)).astype(np.float32)
    prior = RelationPrior(adjacency=np.eye(NUM_CLASSES, dtype=np.float32), c2p={}, source={"rule": "test"})
    config = MjolnirConfig(embed_dim=EMBED, hidden_size=HIDDEN, gcn_out=HIDDEN)
    paths = {}
    for rule in ("largest", "mean"):
        paths[f"policy-{rule}"] = folder / f"policy-{rule}.safetensors"
        save_policy(paths[f"policy-{rule}"], MjolnirO(config, embeddings, prior.adjacency), rule, prior)
    judge = Judge(JudgeConfig(embed_dim=EMBED, frame_dim=FRAME))
    with torch.no_grad():
        judge.final.bias.copy_(torch.tensor([1.0, -1.0]))
    paths["judge"] = folder / "judge.safetensors"
    save_judge(paths["judge"], judge, embeddings, "largest")
    return paths
