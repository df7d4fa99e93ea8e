"""Hyper-parameters of ``ditaeval train``, one visible dataclass per preset.

``paper`` is the original setting (docs/ORIGINAL.md, Training hyper-parameters, and
the paper's Appendix C). ``reduced`` is what fits about 80 minutes on one CPU core and still learns;
it makes the shipped MJOLNIR-o and DITA checkpoints. ``reduced-anneal`` continues a
``reduced`` training from its checkpoint (``--init-from``). ``reduced-72k`` is an earlier
``reduced`` (4 PPO epochs, 72k episodes, judge learning rate 1e-4), which made the shipped
baselines. ``reduced-40k`` is ``reduced`` cut to 40k episodes: the navigation levers'
screening budget. ``smoke`` runs in seconds, for tests.

The navigation levers (docs/ARCHITECTURE.md, "Navigation levers"), each off by default so
every preset trains as it did before they existed: ``action_feedback``,
``long_horizon_share``, ``mirror_share``, ``entropy_coef_final``, ``blocked_move_penalty``.

Units: episodes count finished training episodes (every worker together); steps are
environment steps of one episode; ``rollout_steps`` is the n of the n-step return.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from ditaeval.errors import DitaevalError

# How often a training saves its resume state between validations (``--save-every``): at most
# this much work is lost when it is killed outright (train/stopping.py).
SAVE_EVERY_SECONDS = 600.0

# The paper trains policy and judge jointly for 1.6M episodes, then freezes the judge
# while the policy continues to 3.0M: the judge learns during the first 1.6/3.0 of training.
PAPER_JOINT_FRACTION = 1.6 / 3.0


@dataclass(frozen=True)
class TrainConfig:
    """Everything the trainer reads. Change a preset with ``dataclasses.replace``."""

    preset: str
    # -- episodes ------------------------------------------------------------------------
    total_episodes: int  # finished training episodes over all workers
    num_envs: int  # episodes stepped together (the workers of A3C)
    max_episode_steps: int = 30  # training episodes end after this many actions
    # Lever "horizon": this share of the training episodes runs to its room's evaluation step
    # limit (world.classes.max_steps_for: 100-200, as test episodes) instead of max_episode_steps.
    long_horizon_share: float = 0.0
    scenes_per_room: int | None = None  # None: every scene of the split; k: its first k per room
    # -- actor-critic --------------------------------------------------------------------
    rollout_steps: int = 50  # n of the n-step return (A3C's num_steps)
    gamma: float = 0.99
    gae_lambda: float = 1.0  # GAE tau; 1.0 = plain n-step returns as the original
    entropy_coef: float = 0.01
    # Lever "symmetry" (schedule): None keeps entropy_coef; a value: the coefficient falls (or
    # rises) linearly from entropy_coef at the first episode to this at total_episodes.
    entropy_coef_final: float | None = None
    # Lever "symmetry" (augmentation): this share of the training episodes is seen mirrored
    # left to right (train/mirror.py: box x -> 1 - x, RotateLeft <-> RotateRight).
    mirror_share: float = 0.0
    # Lever "feedback": the policy also reads whether its last action failed (the state did
    # not change, AI2-THOR's lastActionSuccess false); widens the network (MjolnirConfig).
    action_feedback: bool = False
    value_coef: float = 0.5  # loss = policy + value_coef * 0.5 * (R - V)^2, as the original
    max_grad_norm: float = 100.0
    learning_rate: float = 1e-4
    amsgrad: bool = True  # the original's shared Adam uses amsgrad
    train_gcn: bool = True  # False: the GCN (A, W0-W3) stays at its seeded init (trainer doc)
    algorithm: str = "a2c"  # a2c: one step per rollout (the original); ppo: clipped epochs
    ppo_epochs: int = 4  # ppo: passes over each rollout
    ppo_minibatches: int = 4  # ppo: minibatches of whole episode columns per pass
    clip_range: float = 0.2  # ppo: the ratio clip
    lr_schedule: str = "constant"  # or linear: to 0 over total_episodes
    bootstrap_truncated: bool = False  # True: an episode cut by the step limit bootstraps V(s')
    gcn_precision: str = "float32"  # the trained GCN's GEMMs: float32, bfloat16, or auto (bf16 if native)
    # -- rewards (docs/ORIGINAL.md, Rewards) ---------------------------------------------
    step_penalty: float = -0.01
    success_reward: float = 5.0
    parent_shaping: bool = True  # MJOLNIR: first sight of a parent of the target
    dita_shaping: bool = False  # DITA's episode class: -0.03 standing still, +1e-4 x box growth
    blocked_move_penalty: float = 0.0  # lever "cost": added to a step whose MoveAhead was blocked (<= 0)
    # -- judge (DITA only) ---------------------------------------------------------------
    judge_buffer: int = 64  # one focal-loss update per full buffer
    judge_learning_rate: float = 1e-4
    judge_positive_reward: float = 4.0  # a Done step with reward >= this is "stop"
    judge_joint_fraction: float = PAPER_JOINT_FRACTION  # then the judge is frozen
    focal_gamma: float = 0.7
    judge_area_scale: str = "linear"  # log: the judge sees standardised log box area (agents/judge/network.py)
    judge_box_geometry: bool = False  # True: and the box's width, height, bottom edge and the horizon
    # -- validation and checkpoints --------------------------------------------------------
    val_interval_episodes: int = 100_000  # validate and checkpoint this often
    val_per_scene: int = 4  # fixed val episodes per val scene
    val_seed: int = 12345
    val_batch_size: int = 128
    threshold: float = 1.5  # DITA's fusion threshold at validation (paper eq. 2)

    def __post_init__(self):
        if self.algorithm not in ("a2c", "ppo"):
            raise DitaevalError(f"unknown algorithm {self.algorithm!r}: use a2c or ppo")
        if self.lr_schedule not in ("constant", "linear"):
            raise DitaevalError(f"unknown lr_schedule {self.lr_schedule!r}: use constant or linear")
        if self.gcn_precision not in ("float32", "bfloat16", "auto"):
            raise DitaevalError(f"unknown gcn_precision {self.gcn_precision!r}: use float32, bfloat16 or auto")
        if self.num_envs < self.ppo_minibatches and self.algorithm == "ppo":
            raise DitaevalError(f"ppo needs at least {self.ppo_minibatches} envs (one per minibatch)")
        self._check_levers()

    def _check_levers(self) -> None:
        """The navigation levers' ranges (one-line errors; NaN fails every comparison)."""
        for name in ("long_horizon_share", "mirror_share"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise DitaevalError(f"{name} must be a share in 0 .. 1 (got {value})")
        final = self.entropy_coef_final
        if final is not None and not 0.0 <= final < math.inf:
            raise DitaevalError(f"entropy_coef_final must be a finite value >= 0 (got {final})")
        if not -math.inf < self.blocked_move_penalty <= 0.0:
            raise DitaevalError(f"blocked_move_penalty must be a finite value <= 0, a penalty "
                                f"(got {self.blocked_move_penalty})")
        if not isinstance(self.action_feedback, bool):
            raise DitaevalError(f"action_feedback must be true or false (got {self.action_feedback!r})")

    def to_json(self) -> dict:
        return asdict(self)

    def with_overrides(self, **overrides) -> TrainConfig:
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise DitaevalError(f"unknown training setting {unknown[0]!r}")
        return replace(self, **overrides)


PAPER = TrainConfig(
    preset="paper",
    total_episodes=3_000_000,
    num_envs=8,
    rollout_steps=50,
    learning_rate=1e-4,
    val_interval_episodes=100_000,
    val_per_scene=4,
)

REDUCED = TrainConfig(
    preset="reduced",
    total_episodes=120_000,
    num_envs=64,
    rollout_steps=32,
    gae_lambda=0.95,
    learning_rate=3e-4,
    amsgrad=False,
    max_grad_norm=0.5,
    algorithm="ppo",
    ppo_epochs=2,  # 4 taught no more per episode at 1.9x the CPU, 1 taught less (reports/training)
    ppo_minibatches=4,
    train_gcn=True,
    gcn_precision="auto",
    judge_area_scale="log",
    # 10x the original's 1e-4: the judge gets ~500 updates here against the original's
    # thousands, and at 1e-4 it stays far below what its inputs allow (reports/training).
    judge_learning_rate=1e-3,
    val_interval_episodes=4_000,
    val_per_scene=20,
)

# The shipped baselines' preset (their training.json): twice the gradient passes per sample.
REDUCED_72K = replace(REDUCED, preset="reduced-72k", total_episodes=72_000, ppo_epochs=4, judge_learning_rate=1e-4)

# A continuation of a finished ``reduced`` training, started from its checkpoint
# (``ditaeval train --preset reduced-anneal --init-from checkpoints/dita``): 30k more
# episodes with the learning rate falling linearly to 0 (``reduced``'s validation curves are
# flat over their last third at the constant rate), the judge learning throughout (the
# released code never freezes it). reports/training shows what it changed.
REDUCED_ANNEAL = replace(REDUCED, preset="reduced-anneal", total_episodes=30_000, lr_schedule="linear",
                         judge_joint_fraction=1.0)

# The navigation levers' screening budget (a control and each lever, a few seeds each):
# ``reduced`` cut to a third, every other setting kept, so a lever's run differs from the
# control in that lever alone (``ditaeval train --preset reduced-40k --set FIELD=VALUE``).
REDUCED_40K = replace(REDUCED, preset="reduced-40k", total_episodes=40_000)

SMOKE = TrainConfig(
    preset="smoke",
    total_episodes=64,
    num_envs=8,
    scenes_per_room=1,
    rollout_steps=8,
    learning_rate=7e-4,
    train_gcn=False,
    judge_buffer=4,
    val_interval_episodes=32,
    val_per_scene=1,
    val_batch_size=32,
)

PRESETS: dict[str, TrainConfig] = {c.preset: c for c in (REDUCED, REDUCED_ANNEAL, REDUCED_72K, REDUCED_40K,
                                                          PAPER, SMOKE)}


def preset(name: str) -> TrainConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise DitaevalError(f"unknown preset {name!r}: use one of {', '.join(PRESETS)}") from None
