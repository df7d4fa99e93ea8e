"""The runner with the policy agents (real networks, untrained weights) on FloorPlan227."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ditaeval.agents.judge.checkpoint import save_judge
from ditaeval.agents.judge.network import Judge, JudgeConfig
from ditaeval.agents.mjolnir.checkpoint import save_policy
from ditaeval.agents.mjolnir.embeddings import builtin_embeddings
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.agents.registry import make_agent
from ditaeval.cli import app
from ditaeval.evaluate.rollout import evaluate_episodes, evaluate_episodes_reference, record_line
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.source import World

POLICY_AGENTS = ("mjolnir-o", "mjolnir-o+oracle-stop")
BUILTIN_SCENE = "FloorPlan21"  # a test-split kitchen of the built-in world (with frame features)
BUILTIN_FRAME_DIM = 256


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """An untrained MJOLNIR-o policy (seeded) and a judge, saved as checkpoints."""
    folder = tmp_path_factory.mktemp("checkpoints")
    torch.manual_seed(0)
    embeddings = builtin_embeddings()
    adjacency = np.eye(len(embeddings), dtype=np.float32)
    model = MjolnirO(MjolnirConfig(embed_dim=embeddings.shape[1]), embeddings, adjacency)
    prior = RelationPrior(adjacency=adjacency, c2p={}, source={"kind": "test"})
    save_policy(folder / "policy.safetensors", model, "mean", prior, {})
    judge = Judge(JudgeConfig(embed_dim=embeddings.shape[1], frame_dim=48))
    save_judge(folder / "judge.safetensors", judge, embeddings, "largest", {})
    judge = Judge(JudgeConfig(embed_dim=embeddings.shape[1], frame_dim=BUILTIN_FRAME_DIM))
    save_judge(folder / "judge-builtin.safetensors", judge, embeddings, "largest", {})
    save_judge(folder / "judge-other-embeddings.safetensors", judge, 2 * embeddings, "largest", {})
    return folder


@pytest.fixture(scope="module")
def world(reference_data, cache_dir):
    return World.open(reference_data, cache_dir)


def outcomes(records):
    return [([s["action"] for s in r["steps"]], r["success"], r["length"], r["spl"], r["ended_by"])
            for r in records]


def assert_same_up_to_rounding(a, b, tolerance=1e-5, exact=True):
    assert outcomes(a) == outcomes(b)
    if exact:  # the fast path is batch-invariant (rows padded, per-row GEMMs): same bytes
        assert [record_line(r) for r in a] == [record_line(r) for r in b]
    for x, y in zip(a, b, strict=True):
        for s, t in zip(x["steps"], y["steps"], strict=True):
            assert s["decision"] == t["decision"] and s["policy_action"] == t["policy_action"]
            assert abs(s["p_lambda"] - t["p_lambda"]) <= tolerance


@pytest.mark.slow
@pytest.mark.parametrize("name", POLICY_AGENTS)
def test_policy_agents_do_not_depend_on_the_batch(world, checkpoints, name):
    specs = sample_episodes(world, ["FloorPlan227"], per_scene=6, seed=5)
    policy = {"policy": checkpoints / "policy.safetensors"}
    one = evaluate_episodes(world, specs, make_agent(name, 1, policy, 1.5), batch_size=1)
    many = evaluate_episodes(world, specs, make_agent(name, 256, policy, 1.5), batch_size=256)
    assert_same_up_to_rounding(one, many)
    reference = evaluate_episodes_reference(world, specs[:3], make_agent(name, 1, policy, 1.5))
    assert_same_up_to_rounding(reference, many[:3])  # batch 1: the same tables and kernels
    literal_agent = make_agent(name, 1, policy, 1.5)
    literal_agent.use_literal_networks()
    literal = evaluate_episodes_reference(world, specs[:3], literal_agent)
    assert_same_up_to_rounding(literal, many[:3], exact=False)  # other arithmetic
    assert all(s["p_lambda"] is not None and s["p_d"] is None for r in many for s in r["steps"])
    if name == "mjolnir-o+oracle-stop":  # Done exactly where the target is visible
        assert all(r["success"] == (r["ended_by"] == "done") for r in many)


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.mark.slow
def test_run_with_a_policy_checkpoint_records_its_hash(reference_data, checkpoints, tmp_path):
    out = tmp_path / "run"
    result = invoke("run", "--agent", "mjolnir-o", "--policy", checkpoints / "policy.safetensors",
                    "--data-dir", reference_data, "--per-scene", 6, "--out", out)
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    from ditaeval.io import sha256_file

    digest = sha256_file(checkpoints / "policy.safetensors")
    assert manifest["checkpoints"]["policy"]["sha256"] == digest
    assert manifest["config"]["checkpoint_sha256"] == {"policy": digest}
    assert "--policy" in manifest["command"]


def test_wrong_checkpoint_kind_is_one_line(reference_data, checkpoints, tmp_path):
    result = invoke("run", "--agent", "mjolnir-o", "--policy", checkpoints / "judge.safetensors",
                    "--data-dir", reference_data, "--per-scene", 2, "--out", tmp_path / "x")
    assert result.exit_code == 2 and "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "judge checkpoint" in lines[0] and "policy" in lines[0]
    assert not (tmp_path / "x").exists()
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(b"\x00" * 64)
    result = invoke("run", "--agent", "mjolnir-o", "--policy", broken, "--data-dir", reference_data,
                    "--out", tmp_path / "y")
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def builtin_world(cache_dir):
    world = World.open(None, cache_dir)
    world.load(BUILTIN_SCENE)
    return world


@pytest.mark.slow
def test_dita_does_not_depend_on_the_batch(builtin_world, checkpoints):
    assert builtin_world.load(BUILTIN_SCENE).frame_features.dim == BUILTIN_FRAME_DIM
    specs = sample_episodes(builtin_world, [BUILTIN_SCENE], per_scene=8, seed=0)
    files = {"policy": checkpoints / "policy.safetensors",
             "judge": checkpoints / "judge-builtin.safetensors"}
    one = evaluate_episodes(builtin_world, specs, make_agent("dita", 1, files, 1.5), batch_size=1)
    many = evaluate_episodes(builtin_world, specs, make_agent("dita", 64, files, 1.5), batch_size=64)
    assert_same_up_to_rounding(one, many)
    literal_agent = make_agent("dita", 1, files, 1.5)
    literal_agent.use_literal_networks()  # forward_reference, the judge on every detected row
    literal = evaluate_episodes_reference(builtin_world, specs, literal_agent)
    assert_same_up_to_rounding(literal, many, exact=False)
    for x, y in zip(literal, many, strict=True):
        for s, t in zip(x["steps"], y["steps"], strict=True):
            assert (s["p_d"] is None and t["p_d"] is None) or abs(s["p_d"] - t["p_d"]) <= 1e-5
    steps = [s for r in many for s in r["steps"]]
    assert {s["decision"] for s in steps} <= {"fused", "judge_stop", "judge_go", "undetected"}
    for s in steps:  # the judge is consulted exactly where the target is detected
        assert (s["p_d"] is not None) == s["detected"]
        assert (s["decision"] == "undetected") == (not s["detected"])
    for x, y in zip(one, many, strict=True):
        for s, t in zip(x["steps"], y["steps"], strict=True):
            assert (s["p_d"] is None and t["p_d"] is None) or abs(s["p_d"] - t["p_d"]) <= 1e-5


@pytest.mark.slow
@pytest.mark.parametrize("judge,fragments", [
    ("judge.safetensors", ["48", str(BUILTIN_FRAME_DIM)]),
    ("judge-other-embeddings.safetensors", ["other class embeddings"]),
])
def test_judge_not_matching_policy_or_data_is_one_line(builtin_world, cache_dir, checkpoints, tmp_path,
                                                       judge, fragments):
    result = invoke("run", "--agent", "dita", "--policy", checkpoints / "policy.safetensors",
                    "--judge", checkpoints / judge, "--scenes", BUILTIN_SCENE,
                    "--per-scene", 2, "--cache-dir", cache_dir, "--out", tmp_path / "x")
    assert result.exit_code == 2 and "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and all(f in lines[0] for f in fragments), lines
    assert not (tmp_path / "x").exists()
