"""The policy's checkpoint format (MJOLNIR-o): its network, relation prior and box rule.

Tensors: the network's ``state_dict`` (our names) plus ``relation_prior.adjacency`` (the
binary adjacency the policy was initialised from); metadata: the config, the class
embeddings' hash, the box rule and ``RelationPrior.to_metadata()``. Also the original
MJOLNIR-o ``.dat`` weights as a network (``policy_from_original``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.checkpoints import (
    caller_sections,
    expect_classes,
    expect_kind,
    load_state,
    read_checkpoint,
    require_tensors,
    write_checkpoint,
)
from ditaeval.agents.mjolnir.embeddings import class_list_hash, embedding_hash
from ditaeval.agents.mjolnir.encoding import BOX_RULES
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import NUM_CLASSES

ADJACENCY_TENSOR = "relation_prior.adjacency"


@dataclass
class PolicyCheckpoint:
    """A loaded policy: the network (eval mode), its metadata, prior and box rule."""

    model: MjolnirO
    metadata: dict
    prior: RelationPrior

    @property
    def box_rule(self) -> str:
        return self.metadata["box_rule"]

    @property
    def embeddings(self) -> np.ndarray:
        return self.model.all_glove.cpu().numpy().copy()


def save_policy(path: str | Path, model: MjolnirO, box_rule: str, prior: RelationPrior,
                metadata: dict | None = None) -> dict:
    """Write a policy checkpoint; ``metadata``: training config, step counts, validation
    metrics (any JSON-ready dict, keys other than the reserved ones). Returns the header."""
    if box_rule not in BOX_RULES:
        raise DitaevalError(f"unknown box rule {box_rule!r}: use one of {', '.join(BOX_RULES)}")
    embeddings = model.all_glove.detach().cpu().numpy()
    header = caller_sections(metadata)
    header.update(kind="policy", network="mjolnir-o", config=model.config.to_dict(),
                  classes={"count": model.config.num_classes, "sha256": class_list_hash()},
                  embedding_sha256=embedding_hash(embeddings), box_rule=box_rule,
                  relation_prior=prior.to_metadata())
    tensors = dict(model.state_dict())
    tensors[ADJACENCY_TENSOR] = torch.as_tensor(np.asarray(prior.adjacency, dtype=np.float32))
    return write_checkpoint(path, tensors, header)


def load_policy(path: str | Path, num_classes: int = NUM_CLASSES) -> PolicyCheckpoint:
    """Read and check a policy checkpoint."""
    tensors, metadata = read_checkpoint(path)
    expect_kind(path, metadata, "policy")
    expect_classes(path, metadata, num_classes)
    config = MjolnirConfig.from_dict(metadata["config"])
    embeddings = tensors.get("all_glove")
    adjacency = tensors.get(ADJACENCY_TENSOR)
    if embeddings is None or adjacency is None:
        raise DitaevalError(f"{path}: policy checkpoint lacks its embeddings or adjacency; damaged")
    if embedding_hash(embeddings.numpy()) != metadata.get("embedding_sha256"):
        raise DitaevalError(f"{path}: class embeddings do not match the recorded embedding hash")
    try:
        model = MjolnirO(config, embeddings.numpy(), adjacency.numpy())
    except ValueError as err:
        raise DitaevalError(f"{path}: {err}") from None
    load_state(path, model, tensors)
    prior = RelationPrior.from_metadata(metadata["relation_prior"], adjacency.numpy())
    return PolicyCheckpoint(model=model.eval(), metadata=metadata, prior=prior)


# Original MJOLNIR-o names kept as they are (ours were chosen equal); the rest is dropped.
POLICY_NAMES = ("A", "all_glove", "W0.weight", "W1.weight", "W2.weight", "W3.weight",
                "final_mapping.weight", "final_mapping.bias", "embed_action.weight",
                "embed_action.bias", "lstm.weight_ih", "lstm.weight_hh", "lstm.bias_ih",
                "lstm.bias_hh", "actor_linear.weight", "actor_linear.bias",
                "critic_linear.weight", "critic_linear.bias")


POLICY_DROPPED_PREFIXES = ("action_predict_linear.",)


def policy_from_original(state: dict[str, torch.Tensor], path="state dict") -> MjolnirO:
    """An MJOLNIR-o network holding the original weights (sizes read from the shapes)."""
    require_tensors(path, state, POLICY_NAMES)
    unknown = sorted(name for name in state if name not in POLICY_NAMES
                     and not name.startswith(POLICY_DROPPED_PREFIXES))
    if unknown:
        raise DitaevalError(f"{path}: unexpected tensor {unknown[0]!r} for MJOLNIR-o")
    config = MjolnirConfig(num_classes=state["A"].shape[0], embed_dim=state["all_glove"].shape[1],
                           hidden_size=state["lstm.weight_hh"].shape[1],
                           gcn_out=state["final_mapping.weight"].shape[0],
                           gcn_node_out=state["W2.weight"].shape[0],
                           action_embed=state["embed_action.weight"].shape[0],
                           num_actions=state["actor_linear.weight"].shape[0])
    if state["lstm.weight_ih"].shape[1] != config.lstm_input:
        raise DitaevalError(f"{path}: lstm.weight_ih takes {state['lstm.weight_ih'].shape[1]} inputs, "
                            f"the layout gives {config.lstm_input}")
    n = config.num_classes
    try:
        model = MjolnirO(config, state["all_glove"].float().numpy(), np.eye(n, dtype=np.float32))
    except ValueError as err:
        raise DitaevalError(f"{path}: {err}") from None
    load_state(path, model, {name: state[name].float() for name in POLICY_NAMES})
    return model
