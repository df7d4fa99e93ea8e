"""Checkpoints of the frame-map baselines (Target-driven VN, Scene Prior, SAVN, MJOLNIR-r)
and the import of their original state dicts.

Same file format as ``checkpoints.py`` (safetensors, verified JSON metadata) with
``"kind": "baseline"`` and ``"network"`` one of ``BASELINE_NETWORKS``. Tensors: the
network's ``state_dict`` (our names), ``target_embeddings`` (float32 [N, E]: the class
vectors the target embedding input is read from, row = class index) and, for the
networks whose graph is our class graph, ``relation_prior.adjacency``. Metadata adds
``box_rule`` for MJOLNIR-r (its context matrices).

Original names (allenai/savn ``models/basemodel.py``, ``models/savn.py``, ``models/tcn.py``,
``models/gcn.py``; cassieqiuyd/MJOLNIR ``models/mjolnir_r.py``): the Target-driven VN
names are ours; SAVN's ``ll_tc.ll_temporal_block{0,1}.ll_conv1`` are our
``learned_loss_conv.{0,1}``; Scene Prior's ``resnet18.1`` (the frozen ImageNet classifier)
is our ``frame_classifier_{weight,bias}``; MJOLNIR-r's graph tensors move under
``graph.``. Tensors the originals create but never use are dropped
(``*_DROPPED_PREFIXES``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.baselines import BASELINE_AGENTS
from ditaeval.agents.baselines.configs import FrameMapSpec, MjolnirRConfig, ScenePriorConfig, TargetDrivenConfig
from ditaeval.agents.baselines.networks import MjolnirR, ScenePrior, TargetDrivenVN, reads_detection
from ditaeval.agents.baselines.savn import Savn, SavnConfig
from ditaeval.agents.checkpoints import (
    caller_sections,
    expect_classes,
    expect_kind,
    load_state,
    read_checkpoint,
    read_original_state_dict,
    write_checkpoint,
)
from ditaeval.agents.mjolnir.checkpoint import ADJACENCY_TENSOR
from ditaeval.agents.mjolnir.embeddings import class_list_hash, embedding_hash
from ditaeval.agents.mjolnir.encoding import BOX_RULES
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.errors import DitaevalError
from ditaeval.io import sha256_file
from ditaeval.world.classes import NUM_CLASSES

BASELINE_NETWORKS = BASELINE_AGENTS
TARGET_EMBEDDINGS = "target_embeddings"
_CONFIGS = {"tdvn": TargetDrivenConfig, "scene-prior": ScenePriorConfig, "savn": SavnConfig,
            "mjolnir-r": MjolnirRConfig}


def network_name(model: TargetDrivenVN) -> str:
    """The ``network`` name of a baseline module."""
    for cls, name in ((Savn, "savn"), (ScenePrior, "scene-prior"), (MjolnirR, "mjolnir-r"),
                      (TargetDrivenVN, "tdvn")):
        if isinstance(model, cls):
            return name
    raise DitaevalError(f"{type(model).__name__} is not a baseline network")


@dataclass
class BaselineCheckpoint:
    """A loaded baseline: the network (eval mode), its metadata, target embeddings [N, E]
    and relation prior (None when its graph is not over our classes, or it has none)."""

    model: TargetDrivenVN
    metadata: dict
    embeddings: np.ndarray
    prior: RelationPrior | None

    @property
    def network(self) -> str:
        return self.metadata["network"]

    @property
    def box_rule(self) -> str | None:
        """The context matrices' box rule (MJOLNIR-r), else None."""
        return self.metadata.get("box_rule")


def save_baseline(path: str | Path, model: TargetDrivenVN, embeddings: np.ndarray,
                  prior: RelationPrior | None = None, box_rule: str | None = None,
                  metadata: dict | None = None) -> dict:
    """Write a baseline checkpoint. ``embeddings`` [N, E]: the target embeddings of the N
    classes; ``prior``: the relation prior a class graph was initialised from (Scene Prior
    on detections, MJOLNIR-r); ``box_rule``: MJOLNIR-r's (required there, refused
    elsewhere). Returns the header."""
    network = network_name(model)
    embeddings = np.asarray(embeddings, dtype=np.float32)
    if embeddings.ndim != 2 or embeddings.shape[1] != model.visual_config.embed_dim:
        raise DitaevalError(f"target embeddings of shape {embeddings.shape}: the {network} network takes "
                            f"{model.visual_config.embed_dim}-wide ones")
    if (box_rule is None) != (network != "mjolnir-r"):
        raise DitaevalError("a box rule belongs to MJOLNIR-r checkpoints (its context matrices) only")
    if box_rule is not None and box_rule not in BOX_RULES:
        raise DitaevalError(f"unknown box rule {box_rule!r}: use one of {', '.join(BOX_RULES)}")
    header = caller_sections(metadata)
    header.update(kind="baseline", network=network, config=model.config.to_dict(),
                  classes={"count": int(embeddings.shape[0]), "sha256": class_list_hash()},
                  embedding_sha256=embedding_hash(embeddings))
    tensors = dict(model.state_dict())
    tensors[TARGET_EMBEDDINGS] = torch.from_numpy(embeddings.copy())
    if box_rule is not None:
        header["box_rule"] = box_rule
    if prior is not None:
        if not reads_detection(model):
            raise DitaevalError(f"this {network} network has no graph over the classes: no relation prior")
        header["relation_prior"] = prior.to_metadata()
        tensors[ADJACENCY_TENSOR] = torch.as_tensor(np.asarray(prior.adjacency, dtype=np.float32))
    return write_checkpoint(path, tensors, header)


def _build(path, network: str, config, tensors: dict[str, torch.Tensor]) -> TargetDrivenVN:
    """The network of ``config``, its graph sized from the stored node embeddings (``A``
    is then overwritten by the state)."""
    if network in ("tdvn", "savn"):
        return (Savn if network == "savn" else TargetDrivenVN)(config)
    name = "all_glove" if network == "scene-prior" else "graph.all_glove"
    if name not in tensors:
        raise DitaevalError(f"{path}: tensor {name} missing for its network config; the checkpoint is damaged")
    nodes = tensors[name].float().numpy()
    cls = ScenePrior if network == "scene-prior" else MjolnirR
    return cls(config, nodes, np.eye(nodes.shape[0], dtype=np.float32))


def load_baseline(path: str | Path, num_classes: int = NUM_CLASSES, frame_dim: int | None = None) -> BaselineCheckpoint:
    """Read and check a baseline checkpoint; ``frame_dim``: the data's frame feature width."""
    tensors, metadata = read_checkpoint(path)
    expect_kind(path, metadata, "baseline")
    expect_classes(path, metadata, num_classes)
    network = metadata.get("network")
    if network not in _CONFIGS:
        raise DitaevalError(f"{path}: unknown baseline network {network!r}: ditaeval knows "
                            f"{', '.join(BASELINE_NETWORKS)}")
    embeddings = tensors.get(TARGET_EMBEDDINGS)
    if embeddings is None or embedding_hash(embeddings.numpy()) != metadata.get("embedding_sha256"):
        raise DitaevalError(f"{path}: target embeddings missing or not matching the recorded embedding hash")
    try:
        model = _build(path, network, _CONFIGS[network].from_dict(metadata["config"]), tensors)
    except (KeyError, TypeError, ValueError) as err:
        raise DitaevalError(f"{path}: unreadable {network} config ({str(err)[:100]}); the checkpoint is "
                            f"damaged") from None
    frame = model.visual_config.frame
    if frame_dim is not None and frame.dim != frame_dim:
        raise DitaevalError(f"{path}: {network} made for {frame.dim}-wide frame features ({frame.channels} x "
                            f"{frame.height} x {frame.width}), the data has {frame_dim}")
    load_state(path, model, tensors)
    adjacency = tensors.get(ADJACENCY_TENSOR)
    prior = (RelationPrior.from_metadata(metadata["relation_prior"], adjacency.numpy())
             if adjacency is not None and "relation_prior" in metadata else None)
    return BaselineCheckpoint(model=model.eval(), metadata=metadata, embeddings=embeddings.numpy().copy(),
                              prior=prior)


# -- import of the original state dicts --------------------------------------------------------
TDVN_NAMES = tuple(f"{module}.{part}" for module in ("conv1", "embed_glove", "embed_action", "pointwise",
                                                     "critic_linear", "actor_linear")
                   for part in ("weight", "bias")) + tuple(
    f"lstm.{part}" for part in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))
_GRAPH_NAMES = ("A", "all_glove", "W0.weight", "W1.weight", "W2.weight", "final_mapping.weight",
                "final_mapping.bias")
# Original name -> ours, per import kind.
ORIGINAL_NAMES = {
    "tdvn": {name: name for name in TDVN_NAMES},
    "savn": {name: name for name in TDVN_NAMES} | {
        f"ll_tc.ll_temporal_block{block}.ll_conv1.{part}": f"learned_loss_conv.{block}.{part}"
        for block in (0, 1) for part in ("weight", "bias")},
    "scene-prior": {name: name for name in TDVN_NAMES + _GRAPH_NAMES} | {
        "get_word_embed.weight": "get_word_embed.weight", "get_word_embed.bias": "get_word_embed.bias",
        "get_class_embed.weight": "get_class_embed.weight", "get_class_embed.bias": "get_class_embed.bias",
        "resnet18.1.weight": "frame_classifier_weight", "resnet18.1.bias": "frame_classifier_bias"},
    "mjolnir-r": {name: name for name in TDVN_NAMES} | {
        name: f"graph.{name}" for name in _GRAPH_NAMES + ("W3.weight",)},
}
# Created by the originals but never used in their forward passes.
ORIGINAL_DROPPED_PREFIXES = {
    "tdvn": ("action_predict_linear.",),
    "savn": ("action_predict_linear.", "ll_key.", "ll_linear.", "ll_tc.ll_temporal_block0.ll_conv2.",
             "ll_tc.ll_temporal_block1.ll_conv2."),
    "scene-prior": ("action_predict_linear.",),
    "mjolnir-r": ("action_predict_linear.", "resnet18."),
}
ORIGINAL_TITLES = {"tdvn": "Target-driven VN (SAVN's BaseModel)", "savn": "SAVN",
                   "scene-prior": "Scene Prior (SAVN's GCN)", "mjolnir-r": "MJOLNIR-r"}


def _visual_from_original(path, state: dict[str, torch.Tensor], extra_lstm_input: int) -> TargetDrivenConfig:
    """Target-driven VN sizes from the original shapes; the map is square and channel-major
    (the ResNet hdf5 maps the originals read)."""
    visual_channels, channels = state["conv1.weight"].shape[:2]
    fused_channels = state["pointwise.weight"].shape[0]
    positions, rest = divmod(state["lstm.weight_ih"].shape[1] - extra_lstm_input, fused_channels)
    side = math.isqrt(positions)
    if rest or side * side != positions:
        raise DitaevalError(f"{path}: lstm.weight_ih takes {state['lstm.weight_ih'].shape[1]} inputs: not "
                            f"{fused_channels} channels of a square map plus {extra_lstm_input}")
    return TargetDrivenConfig(frame=FrameMapSpec(int(channels), side, side, "chw"),
                              embed_dim=state["embed_glove.weight"].shape[1], visual_channels=int(visual_channels),
                              target_channels=state["embed_glove.weight"].shape[0],
                              action_embed=state["embed_action.weight"].shape[0],
                              fused_channels=int(fused_channels), hidden_size=state["lstm.weight_hh"].shape[1],
                              num_actions=state["actor_linear.weight"].shape[0])


def baseline_from_original(kind: str, state: dict[str, torch.Tensor], path="state dict") -> TargetDrivenVN:
    """The ``kind`` network holding the original weights (sizes read from the shapes)."""
    names = ORIGINAL_NAMES[kind]
    missing = [name for name in names if name not in state]
    if missing:
        raise DitaevalError(f"{path}: no tensor {missing[0]!r}: not an original {ORIGINAL_TITLES[kind]} state dict")
    unknown = sorted(name for name in state if name not in names
                     and not name.startswith(ORIGINAL_DROPPED_PREFIXES[kind]))
    if unknown:
        raise DitaevalError(f"{path}: unexpected tensor {unknown[0]!r} for {ORIGINAL_TITLES[kind]}")
    gcn_out = state["final_mapping.weight"].shape[0] if "final_mapping.weight" in state else 0
    visual = _visual_from_original(path, state, gcn_out)
    try:
        if kind == "tdvn":
            model = TargetDrivenVN(visual)
        elif kind == "savn":
            first = state["ll_tc.ll_temporal_block0.ll_conv1.weight"]
            model = Savn(SavnConfig(visual=visual, adapt_every=first.shape[1], loss_channels=first.shape[0]))
        elif kind == "scene-prior":
            config = ScenePriorConfig(visual=visual, num_nodes=state["A"].shape[0],
                                      node_embed_dim=state["all_glove"].shape[1], score_source="frame-classifier",
                                      score_dim=state["get_class_embed.weight"].shape[1],
                                      node_width=state["get_word_embed.weight"].shape[0], gcn_out=gcn_out)
            model = ScenePrior(config, state["all_glove"].float().numpy(), np.eye(config.num_nodes))
        else:
            config = MjolnirRConfig(visual=visual, num_classes=state["A"].shape[0],
                                    gcn_node_out=state["W2.weight"].shape[0], gcn_out=gcn_out)
            model = MjolnirR(config, state["all_glove"].float().numpy(), np.eye(config.num_classes))
    except ValueError as err:
        raise DitaevalError(f"{path}: {err}") from None
    load_state(path, model, {ours: state[original].float() for original, ours in names.items()})
    return model


def import_baseline(kind: str, source: str | Path, out: str | Path, embeddings: np.ndarray,
                    box_rule: str | None = None, c2p: dict | None = None) -> dict:
    """Convert an original ``tdvn``, ``scene-prior``, ``savn`` or ``mjolnir-r`` state dict
    (torch-saved, loaded with ``weights_only=True``) into a baseline checkpoint.

    ``embeddings`` [N, E]: the target embeddings its inputs use (the originals: 300-d
    GloVe). MJOLNIR-r records the non-zero pattern of its trained ``A`` as its relation
    prior (``c2p`` beside it) and the box rule (default ``mean``, as it was trained); an
    imported Scene Prior keeps the original's own graph and ImageNet class scores.
    """
    state = read_original_state_dict(source)
    model = baseline_from_original(kind, state, source)
    vectors = np.asarray(embeddings, dtype=np.float32)
    if vectors.shape[1] != model.visual_config.embed_dim:
        raise DitaevalError(f"{source}: the {kind} network takes {model.visual_config.embed_dim}-wide target "
                            f"embeddings, the given ones are {vectors.shape[1]} wide; pass the GloVe file "
                            f"(--glove thor_glove/glove_thorv1_300.hdf5)")
    provenance = {"imported_from": {"file": Path(source).name, "sha256": sha256_file(source), "kind": kind}}
    if kind != "mjolnir-r":
        return save_baseline(out, model, vectors, metadata=provenance)
    if model.config.num_classes != vectors.shape[0]:
        raise DitaevalError(f"{source}: MJOLNIR-r's graph has {model.config.num_classes} classes, the class "
                            f"embeddings {vectors.shape[0]}")
    adjacency = (model.graph.A.detach().numpy() != 0).astype(np.float32)
    prior = RelationPrior(adjacency=adjacency, c2p=c2p or {}, source={"kind": "imported", "file": Path(source).name})
    return save_baseline(out, model, vectors, prior, box_rule or "mean", provenance)
