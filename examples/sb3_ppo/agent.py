"""A PPO policy (Stable-Baselines3) as a ditaeval agent:
``ditaeval run --agent examples.sb3_ppo.agent:make_agent --policy ppo.zip``.

It builds, per slot, the observation the gymnasium environment gave the policy in
training (``ditaeval.agents.observations``), asks the policy for its action probabilities
and samples them with the episode's own draw (``uniforms[:, 1]``), as the shipped agents
do: the records do not depend on the batch size or ``--jobs``.
"""

from __future__ import annotations

import numpy as np

from ditaeval.agents.base import DECISION_INDEX, StepResult, sample_categorical
from ditaeval.agents.observations import ObservationBuilder, ObservationSlots
from ditaeval.errors import DitaevalError
from ditaeval.world.scene import DONE


class PPOAgent:
    """The batched Agent protocol over an SB3 policy of ``MultiInputPolicy`` on ``ditaeval.gym``."""

    name = "sb3-ppo"

    def __init__(self, num_slots: int, model, box_rule: str = "largest"):
        self.model = model
        frame = "frame" in model.observation_space.spaces
        self.memory = ObservationSlots(num_slots, ObservationBuilder(box_rule, frame=frame))

    def reset(self, slots, episodes, scenes) -> None:
        self.memory.reset(slots, episodes, scenes)

    def act(self, slots, states, uniforms) -> StepResult:
        import torch

        observation = self.memory.observe(slots, states)
        with torch.no_grad():
            tensors, _ = self.model.policy.obs_to_tensor(observation)
            probs = self.model.policy.get_distribution(tensors).distribution.probs.double().cpu().numpy()
        action = sample_categorical(probs, uniforms[:, 1])
        self.memory.acted(slots, action)
        return StepResult(action=action, p_lambda=probs[:, DONE].copy(), p_d=np.full(len(slots), np.nan),
                          decision=np.full(len(slots), DECISION_INDEX["policy"], dtype=np.int8),
                          policy_action=action.copy())


def make_agent(num_slots, checkpoints, threshold, device, options) -> PPOAgent:
    """The plug-in factory (docs/PLUGINS.md): ``--policy`` is the PPO .zip of ``train.py``."""
    from stable_baselines3 import PPO

    if "policy" not in checkpoints:
        raise DitaevalError("give the PPO model of examples/sb3_ppo/train.py as --policy PATH.zip")
    model = PPO.load(checkpoints["policy"], device=device)
    return PPOAgent(num_slots, model, options.get("box_rule", "largest"))
