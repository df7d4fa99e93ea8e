"""Frame-map baselines: the frame map layout, batched forward = literal forward, SAVN's
per-episode adaptation, checkpoints and the import of original state dicts."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from typer.testing import CliRunner

from ditaeval.agents.baselines.checkpoint import (
    ORIGINAL_NAMES,
    TDVN_NAMES,
    import_baseline,
    load_baseline,
    save_baseline,
)
from ditaeval.agents.baselines.configs import (
    BUILTIN_FRAME_MAP,
    FrameMapSpec,
    MjolnirRConfig,
    ScenePriorConfig,
    TargetDrivenConfig,
    frame_map_spec,
)
from ditaeval.agents.baselines.networks import MjolnirR, ScenePrior, TargetDrivenVN
from ditaeval.agents.baselines.savn import Savn, SavnConfig
from ditaeval.agents.checkpoints import inspect_checkpoint, read_checkpoint, write_checkpoint
from ditaeval.agents.importing import import_original
from ditaeval.agents.mjolnir.checkpoint import load_policy
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.world.builtin.render import frame_features
from ditaeval.world.classes import NUM_CLASSES
from ditaeval.world.scene import FrameFeatures

N, E, HIDDEN = NUM_CLASSES, 12, 16
SPEC = FrameMapSpec(8, 3, 3, "hwc")


def small_visual(dropout: float = 0.0, frame: FrameMapSpec = SPEC) -> TargetDrivenConfig:
    return TargetDrivenConfig(frame=frame, embed_dim=E, visual_channels=6, target_channels=5, action_embed=4,
                              fused_channels=7, hidden_size=HIDDEN, dropout=dropout)


def small_networks(seed: int = 0, dropout: float = 0.0) -> dict:
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    visual = small_visual(dropout)
    embeddings = rng.standard_normal((N, E)).astype(np.float32)
    adjacency = (rng.random((N, N)) < 0.05).astype(np.float32)
    return {
        "tdvn": TargetDrivenVN(visual),
        "scene-prior": ScenePrior(ScenePriorConfig(visual=visual, num_nodes=N, node_embed_dim=E, score_dim=N,
                                                   node_width=8, gcn_out=10), embeddings, adjacency),
        "savn": Savn(SavnConfig(visual=visual)),
        "mjolnir-r": MjolnirR(MjolnirRConfig(visual=visual, num_classes=N, gcn_out=10), embeddings, adjacency),
    }


def row_inputs(batch: int = 5, seed: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"frame": torch.rand(batch, SPEC.dim, generator=g), "target": torch.randn(batch, E, generator=g),
            "detection": (torch.rand(batch, N, generator=g) < 0.1).float(),
            "context": torch.rand(batch, N, 5, generator=g),
            "probs": torch.softmax(torch.randn(batch, 6, generator=g), 1),
            "hidden": (torch.randn(batch, HIDDEN, generator=g), torch.randn(batch, HIDDEN, generator=g))}


def arguments(name: str, x: dict) -> tuple:
    """The forward arguments of network ``name`` from ``row_inputs``."""
    if name == "scene-prior":
        return x["frame"], x["target"], x["detection"], x["probs"], x["hidden"]
    if name == "mjolnir-r":
        return x["frame"], x["target"], x["detection"], x["context"], x["probs"], x["hidden"]
    return x["frame"], x["target"], x["probs"], x["hidden"]


def flat(output) -> list[torch.Tensor]:
    logits, value, (h, c) = output
    return [logits, value, h, c]


# -- the frame map -----------------------------------------------------------------------------
def test_builtin_frame_features_become_channel_maps():
    frames = np.zeros((1, 64, 64, 3), dtype=np.uint8)
    frames[0, :16, 48:, 0] = 255  # red in the top-right cell (row 0, column 3) only
    features = torch.from_numpy(frame_features(frames))
    assert features.shape == (1, BUILTIN_FRAME_MAP.dim)
    frame_map = BUILTIN_FRAME_MAP.to_map(features)
    assert frame_map.shape == (1, 16, 4, 4)
    mean_red = frame_map[0, 0]  # channel 0: mean R of each cell
    assert mean_red[0, 3] == 1.0 and float(mean_red.sum()) == 1.0
    # Per cell the 16 statistics are contiguous: channel k of cell (r, c) is value 16 (4 r + c) + k.
    np.testing.assert_array_equal(frame_map[0].permute(1, 2, 0).reshape(-1).numpy(), features[0].numpy())


def test_resnet_maps_are_channel_major():
    spec = FrameMapSpec(4, 2, 3, "chw")
    values = torch.arange(24.0)[None]
    assert spec.to_map(values)[0, 1, 0, 2] == 1 * 6 + 0 * 3 + 2
    with pytest.raises(DitaevalError, match="frame features are 23 wide"):
        spec.to_map(values[:, :23])
    with pytest.raises(ValueError, match="frame layout"):
        FrameMapSpec(1, 1, 1, "whc")


def test_frame_map_spec_comes_from_the_feature_file():
    def scene(filename, dim):
        return SimpleNamespace(name="FloorPlan1", frame_features=FrameFeatures(Path("s") / filename, (), dim))

    assert frame_map_spec(scene("frame_features.hdf5", 256)) == BUILTIN_FRAME_MAP
    assert frame_map_spec(scene("resnet18_featuremap.hdf5", 25088)) == FrameMapSpec(512, 7, 7, "chw")
    with pytest.raises(DitaevalError, match="8 features per state"):
        frame_map_spec(scene("frame_features.hdf5", 8))
    with pytest.raises(DitaevalError, match="has no frame features"):
        frame_map_spec(SimpleNamespace(name="FloorPlan1", frame_features=None))


# -- batched forward = literal forward ---------------------------------------------------------
@pytest.mark.parametrize("name", ["tdvn", "scene-prior", "savn", "mjolnir-r"])
def test_batched_forward_equals_reference(name):
    model = small_networks()[name].eval()
    args = arguments(name, row_inputs())
    reference = flat(model.forward_reference(*args))
    for got, want in zip(flat(model(*args)), reference, strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    with torch.no_grad():  # the padded evaluation path
        padded = flat(model(*args))
        for got, want in zip(padded, reference, strict=True):
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        # A row's result does not depend on the rest of the batch.
        row = {key: (value[0][2:3], value[1][2:3]) if key == "hidden" else value[2:3]
               for key, value in row_inputs().items()}
        alone = flat(model(*arguments(name, row)))
        for got, want in zip(alone, padded, strict=True):
            torch.testing.assert_close(got, want[2:3], atol=0, rtol=0)


@pytest.mark.parametrize("name", ["scene-prior", "mjolnir-r"])
def test_training_gradients_equal_reference(name):
    model = small_networks()[name].train()
    args = arguments(name, row_inputs())
    gradients = []
    for forward in (model.forward, model.forward_reference):
        model.zero_grad()
        logits, value, (h, _) = forward(*args)
        (logits.square().sum() + value.sum() + h.sum()).backward()
        gradients.append({key: p.grad.clone() for key, p in model.named_parameters()})
    for key, grad in gradients[0].items():
        torch.testing.assert_close(grad, gradients[1][key], atol=1e-5, rtol=1e-4, msg=key)


def test_scene_prior_frame_classifier_scores():
    visual = small_visual()
    config = ScenePriorConfig(visual=visual, num_nodes=7, node_embed_dim=E, score_source="frame-classifier",
                              score_dim=11, node_width=8, gcn_out=10)
    rng = np.random.default_rng(0)
    model = ScenePrior(config, rng.standard_normal((7, E)), np.ones((7, 7))).eval()
    model.frame_classifier_weight.copy_(torch.randn(11, SPEC.channels))
    x = row_inputs()
    pooled = SPEC.to_map(x["frame"]).mean(dim=(2, 3))
    torch.testing.assert_close(model.class_scores(SPEC.to_map(x["frame"]), None),
                               torch.sigmoid(pooled @ model.frame_classifier_weight.T))
    args = (x["frame"], x["target"], None, x["probs"], x["hidden"])
    for got, want in zip(flat(model(*args)), flat(model.forward_reference(*args)), strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    with pytest.raises(DitaevalError, match="reads the detection vector"):
        small_networks()["scene-prior"](*args)


# -- SAVN ---------------------------------------------------------------------------------------
def original_learned_loss(model: Savn, interactions: torch.Tensor) -> torch.Tensor:
    """allenai/savn models/tcn.py + savn.py for one episode [T, F]: Conv1d with the steps as
    channels, Chomp1d, leaky ReLU, twice; then x.pow(2).sum(1).pow(0.5)."""
    x = interactions.unsqueeze(0)
    for dilation, conv in zip((1, 2), model.learned_loss_conv, strict=True):
        x = F.leaky_relu(F.conv1d(x, conv.weight, conv.bias, padding=dilation, dilation=dilation)[:, :, :-dilation])
    return x.squeeze(0).pow(2).sum(1).pow(0.5)


def test_learned_loss_is_the_originals():
    model = small_networks()["savn"]
    interactions = torch.randn(3, 6, HIDDEN + 6)
    for row in range(3):
        torch.testing.assert_close(model.learned_loss(interactions)[row:row + 1],
                                   original_learned_loss(model, interactions[row]))


def run_savn_episodes(model: Savn, frames, targets, lengths, batched: bool):
    """Greedy episodes (argmax actions) with SAVN's adaptation schedule, all rows in one batch
    (``forward``) or one episode at a time (``forward_reference``, batch 1). Returns the
    actions of every episode and its weights at its end."""
    episodes = [list(range(len(lengths)))] if batched else [[e] for e in range(len(lengths))]
    actions, final = {}, {}
    for rows in episodes:
        b = len(rows)
        weights = model.episode_weights(b)
        hidden = model.initial_state(b)
        probs = torch.zeros(b, 6)
        steps, adaptations = torch.zeros(b, dtype=torch.long), torch.zeros(b, dtype=torch.long)
        length = torch.tensor([lengths[e] for e in rows])
        interactions = []
        for t in range(int(length.max())):
            forward = model.forward if batched else model.forward_reference
            logits, _, hidden = forward(frames[rows, t], targets[rows], probs, hidden, weights)
            probs = F.softmax(logits, dim=1)
            interactions.append(model.interaction(hidden[0], logits))
            for i, e in enumerate(rows):
                if t < lengths[e]:
                    actions.setdefault(e, []).append(int(logits[i].argmax()))
            steps += 1
            due = model.adaptation_due(steps, adaptations, steps >= length)
            if due.any():
                weights = model.adapt(weights, torch.stack(interactions[-model.config.adapt_every:], 1), due, False)
                hidden = (hidden[0].detach(), hidden[1].detach())
                adaptations += due.long()
            for i, e in enumerate(rows):
                if t + 1 == lengths[e]:
                    final[e] = {name: value[i].detach().clone() for name, value in weights.items()}
    return actions, final


@pytest.mark.slow
def test_savn_batched_adaptation_equals_episodes_alone():
    model = small_networks(seed=4)["savn"].eval()
    with torch.no_grad():  # sharper logits: the greedy actions vary from step to step
        model.actor_linear.weight.mul_(20.0)
    episodes = 20
    g = torch.Generator().manual_seed(5)
    lengths = [int(n) for n in torch.randint(3, 34, (episodes,), generator=g)]
    frames = torch.rand(episodes, max(lengths), SPEC.dim, generator=g)
    targets = torch.randn(episodes, E, generator=g)
    model.config = SavnConfig(visual=model.visual_config, inner_lr=0.5)  # large steps: actions do change
    batched_actions, batched_weights = run_savn_episodes(model, frames, targets, lengths, batched=True)
    alone_actions, alone_weights = run_savn_episodes(model, frames, targets, lengths, batched=False)
    assert batched_actions == alone_actions
    assert sum(len(set(actions)) for actions in batched_actions.values()) > 2 * episodes
    start = dict(model.named_parameters())
    for e in range(episodes):
        for name, value in batched_weights[e].items():
            torch.testing.assert_close(value, alone_weights[e][name], atol=1e-5, rtol=1e-5)
        moved = not torch.equal(batched_weights[e]["lstm.weight_ih"], start["lstm.weight_ih"])
        assert moved == (lengths[e] > 6), (e, lengths[e])  # adapted iff it lived past 6 steps
    # Adaptation changed the policy: the same episodes on frozen weights act otherwise.
    frozen = SavnConfig(visual=model.visual_config, max_adaptations=0)
    model.config = frozen
    assert run_savn_episodes(model, frames, targets, lengths, batched=True)[0] != batched_actions


def test_savn_meta_gradient_and_row_reset():
    model = small_networks()["savn"].train()
    x = row_inputs(batch=3)
    weights = model.episode_weights(3)
    hidden, rows = x["hidden"], []
    for _ in range(6):
        logits, value, hidden = model(x["frame"], x["target"], x["probs"], hidden, weights)
        rows.append(model.interaction(hidden[0], logits))
    due = torch.tensor([True, False, True])
    adapted = model.adapt(weights, torch.stack(rows, 1), due, create_graph=True)
    assert torch.equal(adapted["conv1.weight"][1], weights["conv1.weight"][1])
    assert not torch.equal(adapted["conv1.weight"][0], weights["conv1.weight"][0])
    logits, value, _ = model(x["frame"], x["target"], x["probs"], hidden, adapted)
    (logits.sum() + value.sum()).backward()
    # The episode loss reaches the learned loss through the inner step (meta-learning).
    assert model.learned_loss_conv[0].weight.grad.abs().sum() > 0
    assert model.lstm.weight_ih.grad.abs().sum() > 0
    reset = model.reset_rows(adapted, torch.tensor([True, False, False]))
    assert torch.equal(reset["conv1.weight"][0], model.conv1.weight)
    assert torch.equal(reset["conv1.weight"][2], adapted["conv1.weight"][2])


# -- checkpoints --------------------------------------------------------------------------------
def prior_of(model) -> RelationPrior:
    adjacency = (model.graph.A if isinstance(model, MjolnirR) else model.A).detach().numpy() != 0
    return RelationPrior(adjacency=adjacency.astype(np.float32), c2p={}, source={"kind": "test"})


@pytest.mark.parametrize("name", ["tdvn", "scene-prior", "savn", "mjolnir-r"])
def test_baseline_round_trip(tmp_path, name):
    model = small_networks(seed=2)[name].eval()
    embeddings = np.random.default_rng(3).standard_normal((N, E)).astype(np.float32)
    path = tmp_path / f"{name}.safetensors"
    graph = name in ("scene-prior", "mjolnir-r")
    save_baseline(path, model, embeddings, prior_of(model) if graph else None,
                  "mean" if name == "mjolnir-r" else None, {"training": {"preset": "test"}})
    loaded = load_baseline(path, frame_dim=SPEC.dim)
    assert loaded.network == name and loaded.metadata["kind"] == "baseline"
    assert loaded.box_rule == ("mean" if name == "mjolnir-r" else None)
    assert (loaded.prior is not None) == graph
    np.testing.assert_array_equal(loaded.embeddings, embeddings)
    assert type(loaded.model) is type(model) and loaded.model.config == model.config
    args = arguments(name, row_inputs())
    with torch.no_grad():
        for got, want in zip(flat(loaded.model(*args)), flat(model(*args)), strict=True):
            torch.testing.assert_close(got, want, atol=0, rtol=0)
    with pytest.raises(DitaevalError, match="made for 72-wide frame features"):
        load_baseline(path, frame_dim=25088)
    with pytest.raises(DitaevalError, match="is a baseline checkpoint, expected a policy"):
        load_policy(path)
    info = inspect_checkpoint(path)
    assert info["network"] == name and "target_embeddings" in info["tensors"]
    result = CliRunner().invoke(app, ["checkpoints", "inspect", str(path)])
    assert result.exit_code == 0 and f"baseline, {name}" in result.output, result.output
    result = CliRunner().invoke(app, ["checkpoints", "inspect", str(path), "--json"])
    assert json.loads(result.output)["config"] == model.config.to_dict()


def test_baseline_refusals(tmp_path):
    networks = small_networks()
    embeddings = np.zeros((N, E), dtype=np.float32)
    model = networks["tdvn"]
    with pytest.raises(DitaevalError, match="12-wide ones"):
        save_baseline(tmp_path / "x.safetensors", model, np.zeros((N, 5)))
    with pytest.raises(DitaevalError, match="box rule belongs to MJOLNIR-r"):
        save_baseline(tmp_path / "x.safetensors", model, embeddings, box_rule="mean")
    with pytest.raises(DitaevalError, match="no graph over the classes"):
        save_baseline(tmp_path / "x.safetensors", model, embeddings, prior_of(networks["mjolnir-r"]))
    with torch.no_grad():
        model.lstm.weight_hh[0, 0] = float("nan")
    with pytest.raises(DitaevalError, match="tensor lstm.weight_hh holds NaN"):
        save_baseline(tmp_path / "x.safetensors", model, embeddings)
    # A tensor of the wrong shape for the recorded config.
    path = tmp_path / "savn.safetensors"
    save_baseline(path, networks["savn"], embeddings)
    tensors, metadata = read_checkpoint(path)
    tensors["pointwise.bias"] = torch.zeros(3)
    write_checkpoint(path, tensors, {key: value for key, value in metadata.items()
                          if key not in ("format", "format_version", "tensors_sha256", "metadata_sha256")})
    with pytest.raises(DitaevalError, match="tensor pointwise.bias has the wrong shape"):
        load_baseline(path)


# -- import of the original state dicts ---------------------------------------------------------
def original_state(kind: str, seed: int = 0, hidden: int = 512) -> dict[str, torch.Tensor]:
    """A state dict with the original's names and sizes (allenai/savn BaseModel / SAVN / GCN,
    cassieqiuyd/MJOLNIR MJOLNIR_R; ResNet map 512 x 7 x 7, GloVe 300, LSTM ``hidden`` 512),
    including the tensors they create but never use."""
    g = torch.Generator().manual_seed(seed)
    gcn = {"scene-prior": 512, "mjolnir-r": 512}.get(kind, 0)
    shapes = {"conv1.weight": (64, 512, 1, 1), "conv1.bias": (64,), "embed_glove.weight": (64, 300),
              "embed_glove.bias": (64,), "embed_action.weight": (10, 6), "embed_action.bias": (10,),
              "pointwise.weight": (64, 138, 1, 1), "pointwise.bias": (64,),
              "lstm.weight_ih": (4 * hidden, 3136 + gcn), "lstm.weight_hh": (4 * hidden, hidden),
              "lstm.bias_ih": (4 * hidden,), "lstm.bias_hh": (4 * hidden,), "critic_linear.weight": (1, hidden),
              "critic_linear.bias": (1,), "actor_linear.weight": (6, hidden), "actor_linear.bias": (6,),
              "action_predict_linear.weight": (6, 2 * (3136 + gcn)), "action_predict_linear.bias": (6,)}
    if kind == "savn":
        shapes |= {"ll_key.weight": (518, 518), "ll_key.bias": (518,), "ll_linear.weight": (518, 518),
                   "ll_linear.bias": (518,),
                   "ll_tc.ll_temporal_block0.ll_conv1.weight": (10, 6, 2),
                   "ll_tc.ll_temporal_block0.ll_conv1.bias": (10,),
                   "ll_tc.ll_temporal_block0.ll_conv2.weight": (10, 10, 2),
                   "ll_tc.ll_temporal_block0.ll_conv2.bias": (10,),
                   "ll_tc.ll_temporal_block1.ll_conv1.weight": (1, 10, 2),
                   "ll_tc.ll_temporal_block1.ll_conv1.bias": (1,),
                   "ll_tc.ll_temporal_block1.ll_conv2.weight": (1, 1, 2),
                   "ll_tc.ll_temporal_block1.ll_conv2.bias": (1,)}
    if kind == "scene-prior":
        shapes |= {"A": (83, 83), "all_glove": (83, 300), "resnet18.1.weight": (1000, 512), "resnet18.1.bias": (1000,),
                   "get_word_embed.weight": (512, 300), "get_word_embed.bias": (512,),
                   "get_class_embed.weight": (512, 1000), "get_class_embed.bias": (512,),
                   "W0.weight": (1024, 1024), "W1.weight": (1024, 1024), "W2.weight": (1, 1024),
                   "final_mapping.weight": (512, 83), "final_mapping.bias": (512,)}
    if kind == "mjolnir-r":
        shapes |= {"A": (101, 101), "all_glove": (101, 300), "resnet18.1.weight": (1000, 512),
                   "resnet18.1.bias": (1000,), "W0.weight": (401, 401), "W1.weight": (401, 401),
                   "W2.weight": (5, 401), "W3.weight": (1, 10), "final_mapping.weight": (512, 101),
                   "final_mapping.bias": (512,)}
    return {name: torch.randn(shape, generator=g) * 0.02 for name, shape in shapes.items()}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["tdvn", "scene-prior", "savn", "mjolnir-r"])
def test_import_original_baselines(tmp_path, kind):
    state = original_state(kind)
    source = tmp_path / f"{kind}.dat"
    torch.save(state, source)
    glove = np.random.default_rng(0).standard_normal((N, 300)).astype(np.float32)
    out = tmp_path / f"{kind}.safetensors"
    header = import_original(kind, source, out, embeddings=glove)
    assert header["network"] == kind and header["imported_from"]["file"] == source.name
    loaded = load_baseline(out, frame_dim=25088)
    assert loaded.model.visual_config.frame == FrameMapSpec(512, 7, 7, "chw")
    ours = loaded.model.state_dict()
    for original, name in ORIGINAL_NAMES[kind].items():
        torch.testing.assert_close(ours[name], state[original], atol=0, rtol=0, msg=original)
    assert loaded.box_rule == ("mean" if kind == "mjolnir-r" else None)
    if kind == "savn":
        assert loaded.model.config.adapt_every == 6 and loaded.model.config.loss_channels == 10
    if kind == "scene-prior":
        assert loaded.model.config.score_source == "frame-classifier" and loaded.prior is None
    x = {"frame": torch.rand(2, 25088), "target": torch.from_numpy(glove[:2]), "probs": torch.full((2, 6), 1 / 6),
         "detection": torch.zeros(2, N), "context": torch.zeros(2, N, 5),
         "hidden": (torch.zeros(2, 512), torch.zeros(2, 512))}
    if kind == "scene-prior":
        x["detection"] = None
    with torch.no_grad():
        logits = loaded.model(*arguments(kind, x))[0]
    assert logits.shape == (2, 6) and bool(torch.isfinite(logits).all())


def test_import_refusals(tmp_path):
    glove = np.zeros((N, 300), dtype=np.float32)
    state = original_state("tdvn", hidden=8)  # small LSTM: these files are written five times
    source = tmp_path / "tdvn.dat"
    torch.save(state | {"extra.weight": torch.zeros(2)}, source)
    with pytest.raises(DitaevalError, match="unexpected tensor 'extra.weight' for Target-driven VN"):
        import_baseline("tdvn", source, tmp_path / "x.safetensors", glove)
    torch.save({k: v for k, v in state.items() if k != "pointwise.bias"}, source)
    with pytest.raises(DitaevalError, match="no tensor 'pointwise.bias'"):
        import_baseline("tdvn", source, tmp_path / "x.safetensors", glove)
    torch.save(state | {"lstm.bias_hh": torch.full((32,), float("inf"))}, source)
    with pytest.raises(DitaevalError, match="lstm.bias_hh holds NaN or infinite values"):
        import_baseline("tdvn", source, tmp_path / "x.safetensors", glove)
    torch.save(state | {"lstm.weight_ih": torch.zeros(32, 3137)}, source)
    with pytest.raises(DitaevalError, match="not 64 channels of a square map"):
        import_baseline("tdvn", source, tmp_path / "x.safetensors", glove)
    assert set(TDVN_NAMES) <= set(state)
    # The original's target embeddings are 300-d GloVe; the built-in vectors are not.
    torch.save(state, source)
    result = CliRunner().invoke(app, ["checkpoints", "import", str(source), "--from", "tdvn",
                                      "--out", str(tmp_path / "x.safetensors")])
    assert result.exit_code != 0 and "--glove" in result.output, result.output
    state = original_state("mjolnir-r")
    torch.save(state, source)
    with pytest.raises(DitaevalError, match="graph has 101 classes, the class embeddings 7"):
        import_baseline("mjolnir-r", source, tmp_path / "x.safetensors", np.zeros((7, 300)))


# -- training: the network over a recorded rollout ----------------------------------------------
@pytest.mark.parametrize("name", ["tdvn", "scene-prior", "mjolnir-r"])
def test_over_rollout_equals_forward_step_by_step(name):
    """The trainer's replay (all rows' inputs at once, the LSTM's recurrence over the rollout,
    memory reset where an episode ended) equals the batched forward called step by step,
    values and gradients."""
    model = small_networks(seed=2)[name].train()
    steps, batch = 5, 3
    x = row_inputs(batch=steps * batch, seed=7)
    x["detection"][1::2] = x["detection"][0:-1:2]  # repeated patterns
    keep = torch.ones(steps, batch)
    keep[1, 0] = keep[3, 2] = 0.0  # episodes that end there
    hidden = (x["hidden"][0][:batch], x["hidden"][1][:batch])
    rows = arguments(name, x)[:-2] + (x["probs"],)
    logits, values = model.over_rollout(rows, steps, hidden, keep)
    (logits.square().sum() + values.sum()).backward()
    fast_grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad()
    h, c = hidden
    want_logits, want_values = [], []
    for t in range(steps):
        step_rows = tuple(None if r is None else r[t * batch:(t + 1) * batch] for r in rows)
        out_logits, out_value, (h, c) = model(*step_rows[:-1], step_rows[-1], (h, c))
        want_logits.append(out_logits)
        want_values.append(out_value[:, 0])
        h, c = h * keep[t][:, None], c * keep[t][:, None]
    want_logits, want_values = torch.stack(want_logits), torch.stack(want_values)
    (want_logits.square().sum() + want_values.sum()).backward()
    torch.testing.assert_close(logits, want_logits, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(values, want_values, atol=1e-5, rtol=1e-5)
    for n, p in model.named_parameters():
        if p.grad is not None:
            torch.testing.assert_close(fast_grads[n], p.grad, atol=1e-4, rtol=1e-4, msg=n)
