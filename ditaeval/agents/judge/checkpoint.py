"""The judge's checkpoint format: its network, the class embeddings it reads and its box rule.

Loading checks the frame width against the data's and, given the policy's, that the
judge was trained with the same class embeddings. Also the original JudgeModelCM
``.dat`` weights as a network (``judge_from_original``).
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
from ditaeval.agents.judge.network import Judge, JudgeConfig
from ditaeval.agents.mjolnir.embeddings import class_list_hash, embedding_hash
from ditaeval.agents.mjolnir.encoding import BOX_RULES
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import NUM_CLASSES


@dataclass
class JudgeCheckpoint:
    model: Judge
    metadata: dict


def save_judge(path: str | Path, model: Judge, embeddings: np.ndarray, box_rule: str,
               metadata: dict | None = None) -> dict:
    """Write a judge checkpoint. ``embeddings``: the [N, E] class vectors its inputs use."""
    if box_rule not in BOX_RULES:
        raise DitaevalError(f"unknown box rule {box_rule!r}: use one of {', '.join(BOX_RULES)}")
    embeddings = np.asarray(embeddings, dtype=np.float32)
    if embeddings.shape[1] != model.config.embed_dim:
        raise DitaevalError(f"embeddings are {embeddings.shape[1]} wide, the judge expects "
                            f"{model.config.embed_dim}")
    header = caller_sections(metadata)
    header.update(kind="judge", network="judge", config=model.config.to_dict(),
                  classes={"count": int(embeddings.shape[0]), "sha256": class_list_hash()},
                  embedding_sha256=embedding_hash(embeddings), box_rule=box_rule)
    return write_checkpoint(path, model.state_dict(), header)


def load_judge(path: str | Path, frame_dim: int | None = None, num_classes: int = NUM_CLASSES,
               embedding_sha256: str | None = None) -> JudgeCheckpoint:
    """Read and check a judge checkpoint; ``frame_dim``: the data's frame feature width."""
    tensors, metadata = read_checkpoint(path)
    expect_kind(path, metadata, "judge")
    expect_classes(path, metadata, num_classes)
    config = JudgeConfig.from_dict(metadata["config"])
    if frame_dim is not None and config.frame_dim != frame_dim:
        raise DitaevalError(f"{path}: judge made for {config.frame_dim}-wide frame features, the data "
                            f"has {frame_dim}; train a judge on this data")
    if embedding_sha256 is not None and metadata.get("embedding_sha256") != embedding_sha256:
        raise DitaevalError(f"{path}: judge was trained with other class embeddings than the policy")
    model = Judge(config)
    load_state(path, model, tensors)
    return JudgeCheckpoint(model=model.eval(), metadata=metadata)


# Original JudgeModelCM names -> ours (each with .weight and .bias).
JUDGE_NAMES = {
    "expand1": "context_branch.0", "expand2": "context_branch.2",
    "suqeeze1": "embedding_branch.0", "suqeeze2": "embedding_branch.2",
    "suqeeze3": "frame_branch.0", "suqeeze4": "frame_branch.2",
    "suqeeze5": "frame_branch.4", "suqeeze6": "frame_branch.6",
    "expand3": "count_branch.0", "finalmapping": "final",
}


def judge_from_original(state: dict[str, torch.Tensor], path="state dict") -> Judge:
    """A judge holding the original JudgeModelCM weights (widths read from the shapes)."""
    names = [f"{old}.{part}" for old in JUDGE_NAMES for part in ("weight", "bias")]
    require_tensors(path, state, names)
    unknown = sorted(set(state) - set(names))
    if unknown:
        raise DitaevalError(f"{path}: unexpected tensor {unknown[0]!r} for the judge")
    config = JudgeConfig(embed_dim=state["suqeeze1.weight"].shape[1],
                         frame_dim=state["suqeeze3.weight"].shape[1],
                         context_width=state["expand1.weight"].shape[1])
    model = Judge(config)
    renamed = {f"{JUDGE_NAMES[old]}.{part}": state[f"{old}.{part}"].float()
               for old in JUDGE_NAMES for part in ("weight", "bias")}
    load_state(path, model, renamed)
    return model
