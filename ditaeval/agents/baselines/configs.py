"""The baselines' configurations: how a frame feature vector is a map (``FrameMapSpec``) and
the sizes of Target-driven VN, Scene Prior and MJOLNIR-r (``networks.py``), each with the
``to_dict`` / ``from_dict`` form their checkpoints record.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Self

import torch

from ditaeval.errors import DitaevalError
from ditaeval.world.offline import FEATURE_FILES
from ditaeval.world.scene import NUM_ACTIONS, Scene

FRAME_LAYOUTS = ("chw", "hwc")
SCORE_SOURCES = ("detection", "frame-classifier")


@dataclass(frozen=True)
class FrameMapSpec:
    """How a state's flat frame feature vector [C H W] is a C x H x W map.

    ``layout``: ``"chw"`` (channel-major: the ResNet hdf5 maps, stored 512 x 7 x 7) or
    ``"hwc"`` (per spatial cell, row-major, C values each: the built-in world's features).
    """

    channels: int = 512
    height: int = 7
    width: int = 7
    layout: str = "chw"

    def __post_init__(self):
        if self.layout not in FRAME_LAYOUTS:
            raise ValueError(f"frame layout must be one of {FRAME_LAYOUTS}, got {self.layout!r}")
        if min(self.channels, self.height, self.width) < 1:
            raise ValueError(f"frame map {self.channels} x {self.height} x {self.width} is empty")

    @property
    def dim(self) -> int:
        return self.channels * self.height * self.width

    def to_map(self, features: torch.Tensor) -> torch.Tensor:
        """features float [B, C H W] -> float32 [B, C, H, W]."""
        if features.shape[-1] != self.dim:
            raise DitaevalError(f"frame features are {features.shape[-1]} wide, the network reads a "
                                f"{self.channels} x {self.height} x {self.width} map ({self.dim})")
        features = features.to(torch.float32)
        if self.layout == "chw":
            return features.reshape(-1, self.channels, self.height, self.width)
        return features.reshape(-1, self.height, self.width, self.channels).permute(0, 3, 1, 2)


RESNET_FRAME_MAP = FrameMapSpec(512, 7, 7, "chw")
# ditaeval/world/builtin/render.py frame_features: 4 x 4 cells, 16 statistics per cell.
BUILTIN_FRAME_MAP = FrameMapSpec(16, 4, 4, "hwc")
_FRAME_MAPS = dict(zip(FEATURE_FILES, (RESNET_FRAME_MAP, BUILTIN_FRAME_MAP), strict=True))


def frame_map_spec(scene: Scene) -> FrameMapSpec:
    """The map layout of the scene's frame features, from the file they come from."""
    features = scene.frame_features
    if features is None:
        raise DitaevalError(f"{scene.name} has no frame features ({' or '.join(FEATURE_FILES)}): "
                            f"the baselines read the frame map")
    spec = _FRAME_MAPS[features.path.name]
    if features.dim != spec.dim:
        raise DitaevalError(f"{features.path}: {features.dim} features per state, a {features.path.name} "
                            f"map has {spec.channels} x {spec.height} x {spec.width} = {spec.dim}")
    return spec


def config_from_dict(cls, values: dict):
    """A (possibly nested) config dataclass from its ``to_dict`` form; unknown keys ignored."""
    casts = {"int": int, "float": float, "str": str}
    kwargs = {}
    for name, spec in cls.__dataclass_fields__.items():
        if name in values:
            nested = _NESTED_CONFIGS.get(spec.type)
            kwargs[name] = config_from_dict(nested, values[name]) if nested else casts[spec.type](values[name])
    return cls(**kwargs)


class DictConfig:
    """``to_dict`` / ``from_dict`` of the baselines' config dataclasses (checkpoint metadata)."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> Self:
        return config_from_dict(cls, values)


@dataclass(frozen=True)
class TargetDrivenConfig(DictConfig):
    """Sizes of the Target-driven VN visual stream and head (defaults: the original's)."""

    frame: FrameMapSpec = RESNET_FRAME_MAP
    embed_dim: int = 300  # target embedding width
    visual_channels: int = 64  # conv1 output
    target_channels: int = 64  # embed_glove output
    action_embed: int = 10  # embed_action output
    fused_channels: int = 64  # pointwise output
    hidden_size: int = 512
    num_actions: int = NUM_ACTIONS
    dropout: float = 0.25

    @property
    def visual_width(self) -> int:
        """Width of the flattened visual stream: fused_channels H W."""
        return self.fused_channels * self.frame.height * self.frame.width


@dataclass(frozen=True)
class ScenePriorConfig(DictConfig):
    """Sizes of Scene Prior: the visual stream plus the class-graph GCN."""

    visual: TargetDrivenConfig = field(default_factory=TargetDrivenConfig)
    num_nodes: int = 101  # graph nodes n
    node_embed_dim: int = 300  # width of the nodes' word embeddings (all_glove)
    score_source: str = "detection"
    score_dim: int = 101  # class scores S: N detections, or the classifier's 1000
    node_width: int = 512  # each half of a node feature (class part | word part)
    gcn_out: int = 512

    def __post_init__(self):
        if self.score_source not in SCORE_SOURCES:
            raise ValueError(f"score_source must be one of {SCORE_SOURCES}, got {self.score_source!r}")


@dataclass(frozen=True)
class MjolnirRConfig(DictConfig):
    """Sizes of MJOLNIR-r: the visual stream plus MJOLNIR's object graph over N classes
    (the graph's class embeddings are as wide as the target embedding)."""

    visual: TargetDrivenConfig = field(default_factory=TargetDrivenConfig)
    num_classes: int = 101
    gcn_node_out: int = 5  # width of H3
    gcn_out: int = 512

    @property
    def embed_dim(self) -> int:
        return self.visual.embed_dim


_NESTED_CONFIGS = {"FrameMapSpec": FrameMapSpec, "TargetDrivenConfig": TargetDrivenConfig}
