"""Checkpoints: round trip, refusals (one line, exit != 0), import of original state dicts."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ditaeval.agents.checkpoints import inspect_checkpoint, read_original_state_dict
from ditaeval.agents.importing import import_original
from ditaeval.agents.judge.checkpoint import load_judge, save_judge
from ditaeval.agents.judge.network import Judge, JudgeConfig
from ditaeval.agents.mjolnir.checkpoint import load_policy, save_policy
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.cli import app
from ditaeval.errors import DitaevalError

N, E, F = 101, 300, 48


def small_policy(seed=0):
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    adjacency = (rng.random((N, N)) < 0.05).astype(np.float32)
    model = MjolnirO(MjolnirConfig(), rng.standard_normal((N, E)).astype(np.float32), adjacency)
    prior = RelationPrior(adjacency=adjacency, c2p={"Kitchen": {"Mug": {"Sink": 0.5}}},
                          source={"kind": "test"})
    return model, prior


def policy_inputs(batch=6, seed=2):
    g = torch.Generator().manual_seed(seed)
    detection = (torch.rand(batch, N, generator=g) < 0.1).float()
    context = torch.rand(batch, N, 5, generator=g)
    probs = torch.softmax(torch.randn(batch, 6, generator=g), 1)
    hidden = (torch.randn(batch, 512, generator=g), torch.randn(batch, 512, generator=g))
    return detection, context, probs, hidden


@pytest.fixture()
def policy_file(tmp_path):
    model, prior = small_policy()
    path = tmp_path / "policy.safetensors"
    save_policy(path, model, "mean", prior, {"training": {"preset": "test"}, "steps": {"episodes": 7},
                                             "validation": {"sr": 0.25}})
    return path, model


def test_policy_round_trip(policy_file):
    path, model = policy_file
    loaded = load_policy(path)
    assert loaded.box_rule == "mean" and loaded.metadata["steps"] == {"episodes": 7}
    assert loaded.metadata["kind"] == "policy" and loaded.metadata["classes"]["count"] == N
    assert loaded.prior.c2p == {"Kitchen": {"Mug": {"Sink": 0.5}}}
    np.testing.assert_array_equal(loaded.prior.adjacency, small_policy()[1].adjacency)
    inputs = policy_inputs()
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(*inputs)[0], model.eval()(*inputs)[0], atol=0, rtol=0)


def test_judge_round_trip_and_frame_width(tmp_path):
    torch.manual_seed(0)
    judge = Judge(JudgeConfig(embed_dim=E, frame_dim=F))
    path = tmp_path / "judge.safetensors"
    embeddings = np.random.default_rng(0).standard_normal((N, E)).astype(np.float32)
    save_judge(path, judge, embeddings, "largest", {"validation": {"accuracy": 0.9}})
    loaded = load_judge(path, frame_dim=F)
    x = torch.randn(3, judge.config.input_dim)
    torch.testing.assert_close(loaded.model(x), judge.eval()(x))
    with pytest.raises(DitaevalError, match="48-wide frame features, the data has 25088"):
        load_judge(path, frame_dim=25088)
    with pytest.raises(DitaevalError, match="is a judge checkpoint, expected a policy"):
        load_policy(path)


def flip_byte(path, position):
    data = bytearray(path.read_bytes())
    data[position] ^= 0x01
    path.write_bytes(bytes(data))


def cli_fails(args, match):
    result = CliRunner().invoke(app, args)
    assert result.exit_code != 0
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    assert match in lines[0], lines[0]


def test_flipped_byte_in_tensor_data_is_refused(policy_file):
    path, _ = policy_file
    flip_byte(path, path.stat().st_size - 100)
    with pytest.raises(DitaevalError, match="tensor data does not match its checksum"):
        load_policy(path)
    cli_fails(["checkpoints", "inspect", str(path)], "corrupt checkpoint")


def test_flipped_byte_in_metadata_is_refused(policy_file):
    path, _ = policy_file
    data = path.read_bytes()
    position = data.index(b"preset") + 14  # inside the JSON string "test"
    flip_byte(path, position)
    with pytest.raises(DitaevalError, match="corrupt checkpoint|truncated"):
        load_policy(path)


def test_truncated_and_foreign_files_are_refused(policy_file, tmp_path):
    path, _ = policy_file
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    cli_fails(["checkpoints", "inspect", str(path)], "truncated or not a safetensors checkpoint")
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"x": torch.zeros(2)}, str(foreign))
    cli_fails(["checkpoints", "inspect", str(foreign)], "unknown format")
    cli_fails(["checkpoints", "inspect", str(tmp_path / "missing.safetensors")], "no such checkpoint")


def test_wrong_class_count_is_refused(tmp_path):
    rng = np.random.default_rng(0)
    model = MjolnirO(MjolnirConfig(num_classes=20, embed_dim=8),
                     rng.standard_normal((20, 8)).astype(np.float32), np.eye(20))
    path = tmp_path / "small.safetensors"
    save_policy(path, model, "largest", RelationPrior(np.eye(20, dtype=np.float32), {}))
    with pytest.raises(DitaevalError, match="made for 20 object classes, this world has 101"):
        load_policy(path)
    assert load_policy(path, num_classes=20).model.config.num_classes == 20


def test_inspect_prints_metadata(policy_file):
    path, _ = policy_file
    result = CliRunner().invoke(app, ["checkpoints", "inspect", str(path), "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["kind"] == "policy" and info["box_rule"] == "mean"
    assert info["validation"] == {"sr": 0.25} and info["tensors"]["lstm.weight_ih"][1] == [2048, 1027]
    assert info == inspect_checkpoint(path) | {"path": str(path)}
    table = CliRunner().invoke(app, ["checkpoints", "inspect", str(path)])
    assert table.exit_code == 0 and "mjolnir-o" in table.output


# -- import of the original layout -------------------------------------------------------------
def original_policy_state(model: MjolnirO) -> dict[str, torch.Tensor]:
    """The state dict MJOLNIR-o's torch.save(model.state_dict()) would hold, built by hand."""
    ours = model.state_dict()
    state = {name: ours[name].clone() for name in (
        "A", "all_glove", "W0.weight", "W1.weight", "W2.weight", "W3.weight",
        "final_mapping.weight", "final_mapping.bias", "embed_action.weight", "embed_action.bias",
        "lstm.weight_ih", "lstm.weight_hh", "lstm.bias_ih", "lstm.bias_hh",
        "actor_linear.weight", "actor_linear.bias", "critic_linear.weight", "critic_linear.bias")}
    state["action_predict_linear.weight"] = torch.randn(6, 1024)
    state["action_predict_linear.bias"] = torch.randn(6)
    return state


def original_judge_state(frame_dim=F, seed=0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shapes = {"expand1": (32, 5), "expand2": (64, 32), "suqeeze1": (128, E), "suqeeze2": (64, 128),
              "suqeeze3": (1024, frame_dim), "suqeeze4": (1024, 1024), "suqeeze5": (512, 1024),
              "suqeeze6": (64, 512), "expand3": (10, 1), "finalmapping": (2, 202)}
    state = {}
    for name, (rows, cols) in shapes.items():
        state[f"{name}.weight"] = torch.randn(rows, cols, generator=g) / cols ** 0.5
        state[f"{name}.bias"] = torch.randn(rows, generator=g) * 0.1
    return state


def reference_judge(state, x):
    """JudgeModelCM's forward, written from the original layout."""
    lin = torch.nn.functional.linear
    act = torch.nn.functional.leaky_relu

    def branch(v, names):
        for name in names:
            v = act(lin(v, state[f"{name}.weight"], state[f"{name}.bias"]))
        return v

    context, emb, frame, count = torch.split(x, [5, E, F, 1], dim=1)
    joined = torch.cat([branch(context, ["expand1", "expand2"]), branch(emb, ["suqeeze1", "suqeeze2"]),
                        branch(frame, ["suqeeze3", "suqeeze4", "suqeeze5", "suqeeze6"]),
                        branch(count, ["expand3"])], dim=1)
    return torch.softmax(lin(joined, state["finalmapping.weight"], state["finalmapping.bias"]), 1)


def test_import_policy_equals_native(tmp_path):
    model, _ = small_policy(seed=3)
    source = tmp_path / "mjolnir.dat"
    torch.save(original_policy_state(model), source)
    out = tmp_path / "imported.safetensors"
    result = CliRunner().invoke(app, ["checkpoints", "import", str(source), "--from", "mjolnir-o",
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    imported = load_policy(out)
    assert imported.box_rule == "mean"
    assert imported.metadata["imported_from"]["file"] == "mjolnir.dat"
    inputs = policy_inputs()
    with torch.no_grad():
        for got, want in zip(imported.model(*inputs)[:2], model.eval()(*inputs)[:2], strict=True):
            torch.testing.assert_close(got, want, atol=0, rtol=0)


def test_import_judge_equals_original_layout(tmp_path):
    state = original_judge_state()
    source = tmp_path / "judge.dat"
    torch.save(state, source)
    embeddings = np.random.default_rng(1).standard_normal((N, E)).astype(np.float32)
    out = tmp_path / "judge.safetensors"
    import_original("judge", source, out, embeddings=embeddings)
    judge = load_judge(out, frame_dim=F).model
    x = torch.randn(4, 5 + E + F + 1)
    with torch.no_grad():
        torch.testing.assert_close(judge(x), reference_judge(state, x), atol=1e-6, rtol=1e-5)
    # Without GloVe the built-in vectors are 384 wide: refused with advice.
    cli_fails(["checkpoints", "import", str(source), "--from", "judge", "--out",
               str(tmp_path / "x.safetensors")], "--glove")


class RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("protocol", [2, pickle.HIGHEST_PROTOCOL])
def test_pickle_that_runs_code_is_refused(tmp_path, protocol):
    marker = tmp_path / "pwned"
    source = tmp_path / "evil.dat"
    source.write_bytes(pickle.dumps({"A": RunsCode(marker)}, protocol=protocol))
    cli_fails(["checkpoints", "import", str(source), "--from", "mjolnir-o", "--out",
               str(tmp_path / "out.safetensors")], "refused")
    assert not marker.exists()
    assert not (tmp_path / "out.safetensors").exists()


def test_non_tensor_contents_are_refused(tmp_path):
    source = tmp_path / "nested.dat"
    torch.save({"model": {"A": torch.zeros(2)}}, source)
    with pytest.raises(DitaevalError, match="not a flat dict of named tensors"):
        read_original_state_dict(source)
    listed = tmp_path / "list.dat"
    torch.save([torch.zeros(2)], listed)
    with pytest.raises(DitaevalError, match="refused"):
        read_original_state_dict(listed)
    partial = tmp_path / "partial.dat"
    torch.save({"A": torch.zeros(N, N)}, partial)
    cli_fails(["checkpoints", "import", str(partial), "--from", "mjolnir-o", "--out",
               str(tmp_path / "o.safetensors")], "not an original MJOLNIR-o state dict")
