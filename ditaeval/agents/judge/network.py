"""DITA's judge network (the original's JudgeModelCM) and the focal loss (paper eq. 1).

Its layout follows docs/ORIGINAL.md, Networks, so the original judge weights map onto it one
to one (``judge/checkpoint.judge_from_original`` does the renaming). With gradients off it pads its
rows as the policy does (``mjolnir.networks.MIN_INVARIANT_ROWS``), so a state's P(stop) does
not depend on the batch it was judged in.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ditaeval.agents.mjolnir.encoding import GEOMETRY_WIDTH
from ditaeval.agents.mjolnir.networks import CONTEXT_WIDTH, eval_linear, eval_sequential, pad_rows
from ditaeval.world.scene import FRAME_SIZE

AREA_SCALES = ("linear", "log")
# Standardising log(area share): log(1 / 300^2) = -11.4 (one pixel) .. 0 (the whole frame).
LOG_AREA_CENTRE, LOG_AREA_SPREAD, ONE_PIXEL_AREA = -6.0, 2.5, 1.0 / FRAME_SIZE ** 2
# The same for a side (width or height share): log(1 / 300) = -5.7 .. 0; area = width x height.
LOG_SIDE_CENTRE, LOG_SIDE_SPREAD, ONE_PIXEL_SIDE = -3.0, 1.25, 1.0 / FRAME_SIZE


@dataclass(frozen=True)
class JudgeConfig:
    """Sizes of the judge (JudgeModelCM). ``frame_dim`` comes from the data."""

    embed_dim: int = 300
    frame_dim: int = 25088
    context_width: int = CONTEXT_WIDTH
    # How the context branch sees the box area (input column 3, a share of the frame):
    # "linear" as the original; "log": standardised log area (see ``Judge.logits``).
    area_scale: str = "linear"
    # True: the context branch also reads the target box's width, height and bottom edge
    # and the camera horizon (``GEOMETRY_WIDTH`` columns after the target row). Not in the
    # original; measured without a gain in DITA's SR (reports/training/README.md).
    box_geometry: bool = False

    def __post_init__(self):
        if self.area_scale not in AREA_SCALES:
            raise ValueError(f"area_scale must be one of {AREA_SCALES}, got {self.area_scale!r}")

    @property
    def branch_width(self) -> int:
        """Input width of the context branch: the target row, plus the geometry columns."""
        return self.context_width + (GEOMETRY_WIDTH if self.box_geometry else 0)

    @property
    def input_dim(self) -> int:
        return self.branch_width + self.embed_dim + self.frame_dim + 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> JudgeConfig:
        sizes = {key: int(values[key]) for key in ("embed_dim", "frame_dim", "context_width") if key in values}
        return cls(**sizes, area_scale=str(values.get("area_scale", "linear")),  # older files: linear
                   box_geometry=bool(values.get("box_geometry", False)))  # older files: no geometry


def _mlp(widths: list[int]) -> nn.Sequential:
    """Linear layers of the given widths, each followed by LeakyReLU."""
    layers: list[nn.Module] = []
    for low, high in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Linear(low, high), nn.LeakyReLU()]
    return nn.Sequential(*layers)


class Judge(nn.Module):
    """DITA's judge: P(stop), P(go on) from one state's judge input.

    Input [B, C + E + F + 1] = [target row of the context matrix (C = 5), or with
    ``box_geometry`` the row and the box's width, height, bottom edge and the horizon
    (C = 9) | target embedding | frame feature | target instance count / 10]; output
    probabilities [B, 2], index 0 = stop. Branches: context C->32->64, embedding
    E->128->64, frame F->1024->1024->512->64, count 1->10; concatenated (202) ->
    Linear(202->2) -> softmax.
    """

    def __init__(self, config: JudgeConfig):
        super().__init__()
        self.config = config
        self.context_branch = _mlp([config.branch_width, 32, 64])
        self.embedding_branch = _mlp([config.embed_dim, 128, 64])
        self.frame_branch = _mlp([config.frame_dim, 1024, 1024, 512, 64])
        self.count_branch = _mlp([1, 10])
        self.final = nn.Linear(64 + 64 + 64 + 10, 2)

    def logits(self, judge_input: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        x = judge_input.to(torch.float32)
        split = [cfg.branch_width, cfg.embed_dim, cfg.frame_dim, 1]
        context, embedding, frame, count = torch.split(x, split, dim=1)
        if cfg.area_scale == "log":
            # A raw area share is mostly far below 0.1 and the branch barely uses it; its log
            # spreads the near-far range evenly (reports/training/judge_probe.md: AUC +0.06).
            columns = list(torch.split(context, 1, dim=1))
            columns[3] = _standard_log(columns[3], ONE_PIXEL_AREA, LOG_AREA_CENTRE, LOG_AREA_SPREAD)
            if cfg.box_geometry:  # width and height, for the same reason
                for index in (cfg.context_width, cfg.context_width + 1):
                    columns[index] = _standard_log(columns[index], ONE_PIXEL_SIDE, LOG_SIDE_CENTRE,
                                                   LOG_SIDE_SPREAD)
            context = torch.cat(columns, dim=1)
        joined = torch.cat([eval_sequential(self.context_branch, context),
                            eval_sequential(self.embedding_branch, embedding),
                            eval_sequential(self.frame_branch, frame),
                            eval_sequential(self.count_branch, count)], dim=1)
        return eval_linear(self.final, joined)

    def forward(self, judge_input: torch.Tensor) -> torch.Tensor:
        """judge_input [B, C + E + F + 1] -> probabilities [B, 2] (index 0 = stop).

        With gradients off the rows are padded to ``MIN_INVARIANT_ROWS`` (see there)."""
        if torch.is_grad_enabled():
            return F.softmax(self.logits(judge_input), dim=1)
        return F.softmax(self.logits(pad_rows(judge_input)), dim=1)[:judge_input.shape[0]]


def _standard_log(share: torch.Tensor, floor: float, centre: float, spread: float) -> torch.Tensor:
    """(log(share clamped to >= floor) - centre) / spread: a frame share on a log scale."""
    return (torch.log(share.clamp_min(floor)) - centre) / spread


def focal_loss(probs: torch.Tensor, labels: torch.Tensor, gamma: float) -> torch.Tensor:
    """Mean focal loss on probabilities (paper eq. 1): -(1 - p_t)^gamma log p_t.

    probs [B, C] (rows sum to 1); labels int [B], the index of the true class (for the
    judge: 0 = should stop, 1 = should go on). gamma = 0 gives cross entropy.
    """
    picked = probs.gather(1, labels.long().view(-1, 1)).squeeze(1).clamp_min(1e-12)
    # For gamma < 1 the derivative of (1 - p)^gamma is infinite at p = 1, which float32
    # reaches on a confident row (inf x 0 = NaN in backward): floored at the smallest
    # normal float, such a row gets the zero gradient its zero loss has.
    remaining = (1.0 - picked).clamp_min(torch.finfo(picked.dtype).tiny)
    return (-(remaining ** gamma) * torch.log(picked)).mean()
