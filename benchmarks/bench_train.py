"""Training throughput: the batched trainer vs a batch-1 A3C-style reference loop.

Prints env-steps/s of
- ``reference``: one episode at a time, as one original A3C worker: the literal network
  forward (``MjolnirO.forward_reference``) at batch 1 each step, the whole network
  trained, one backward + Adam step per episode (its rollout of <= 30 steps);
- ``batched, reduced preset as set``: ``ditaeval.train.trainer.train`` with the ``reduced``
  preset as it stands (its algorithm, envs, rollout, epochs and GCN setting);
- ``batched, all weights trained``: the same with ``train_gcn=True``, the GCN's GEMMs in
  float32 and in ``auto`` precision (bfloat16 where the CPU has bf16 units);
and the ratios against the reference, all in this one run, one thread. With PPO's epochs
an env step costs several gradient passes, so env-steps/s fall by about that factor.

Usage: ``python benchmarks/bench_train.py [--seconds 30]``. Uses the real FloorPlan227
beside the repo when present, else built-in FloorPlan1.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from training_marks import rates, update_marks  # noqa: E402

from ditaeval.agents.base import sample_categorical  # noqa: E402
from ditaeval.agents.mjolnir.embeddings import world_embeddings  # noqa: E402
from ditaeval.agents.mjolnir.encoding import ObservationEncoder  # noqa: E402
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO  # noqa: E402
from ditaeval.agents.mjolnir.relations import RelationPrior  # noqa: E402
from ditaeval.train.config import REDUCED  # noqa: E402
from ditaeval.train.forward import encode  # noqa: E402
from ditaeval.train.rewards import RewardConfig, step_rewards  # noqa: E402
from ditaeval.train.state import gcn_dtype  # noqa: E402
from ditaeval.train.training_episodes import TrainingEpisodes, parent_table  # noqa: E402
from ditaeval.world.classes import NUM_CLASSES  # noqa: E402
from ditaeval.world.scene import DONE  # noqa: E402
from ditaeval.world.source import World  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "thor_v1_offline_data"


def pick_world(cache: Path) -> tuple[World, str, Path | None]:
    if (REFERENCE / "FloorPlan227" / "graph.json").is_file():
        return World.open(REFERENCE, cache), "FloorPlan227", REFERENCE
    return World.open(None, cache), "FloorPlan1", None


def reference_loop(world: World, scene_name: str, seconds: float, warmup: int = 3) -> float:
    """A3C worker, batch 1: env-steps/s over ``seconds`` (whole episodes), after ``warmup``
    episodes (torch's first backward and optimizer step import and allocate a lot)."""
    torch.manual_seed(0)
    scene = world.load(scene_name)
    embeddings = world_embeddings(world)
    encoder = ObservationEncoder(embeddings, "mean")
    prior = RelationPrior.from_scenes([scene])
    policy = MjolnirO(MjolnirConfig(embed_dim=embeddings.shape[1]), embeddings, prior.adjacency)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-4, amsgrad=True)
    envs = TrainingEpisodes([scene], parent_table(prior, [scene]), 1, 30)
    rng = np.random.default_rng(0)
    config = RewardConfig()
    steps = 0
    episodes = 0
    start = time.perf_counter()
    while episodes < warmup or time.perf_counter() - start < seconds:
        if episodes == warmup:
            steps, start = 0, time.perf_counter()
        episodes += 1
        envs.start(np.array([0]), rng)
        hidden = policy.initial_state(1)
        prev = torch.zeros(1, 6)
        log_probs, entropies, values, rewards = [], [], [], []
        for _ in range(30):
            state, target = envs.env.state.copy(), envs.env.target
            detection, context, _ = encode(encoder, [(scene, np.array([0]))], state, target)
            logits, value, hidden = policy.forward_reference(
                torch.from_numpy(detection), torch.from_numpy(context), prev, hidden)
            log_prob = F.log_softmax(logits, dim=1)
            probs = log_prob.exp()
            action = sample_categorical(probs.detach().numpy(), rng.random(1))
            next_state = scene.next_state[state, action]
            success = (action == DONE) & scene.visible_class[state, target]
            reward = step_rewards(action, state, next_state, success,
                                  scene.visible_class[next_state], envs.parent_probs,
                                  envs.seen_parents, config)
            log_probs.append(log_prob[0, int(action[0])])
            entropies.append(-(probs * log_prob).sum())
            values.append(value[0, 0])
            rewards.append(float(reward[0]))
            envs.env.state[:] = next_state
            prev = probs.detach()
            steps += 1
            if action[0] == DONE:
                break
        # The original worker's loss: R backwards, GAE with tau 1.0, episode-terminal.
        big_r, gae = 0.0, 0.0
        policy_loss = value_loss = 0.0
        next_value = 0.0
        for t in reversed(range(len(rewards))):
            big_r = 0.99 * big_r + rewards[t]
            value_loss = value_loss + 0.5 * (big_r - values[t]) ** 2
            delta = rewards[t] + 0.99 * next_value - float(values[t].detach())
            gae = gae * 0.99 + delta
            next_value = float(values[t].detach())
            policy_loss = policy_loss - log_probs[t] * gae - 0.01 * entropies[t]
        optimizer.zero_grad()
        (policy_loss + 0.5 * value_loss).backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 100.0)
        optimizer.step()
    return steps / (time.perf_counter() - start)


def batched(data_dir: Path | None, cache: Path, scene_name: str, episodes: int,
            **overrides) -> float:
    """env-steps/s of the trainer between its first and last update (no validation)."""
    config = REDUCED.with_overrides(total_episodes=episodes, val_interval_episodes=10**9,
                                    val_per_scene=1, **overrides)
    return rates(update_marks(agent="mjolnir-o", config=config, data_dir=data_dir, cache_dir=cache,
                              train_scenes=[scene_name], val_scenes=[scene_name]))[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="reference loop duration")
    parser.add_argument("--episodes", type=int, default=3000, help="batched run length")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cache = Path(os.environ.get("DITAEVAL_CACHE") or tempfile.mkdtemp(prefix="bench-train-"))
    world, scene_name, data_dir = pick_world(cache)
    world.load(scene_name)
    print(f"scene {scene_name}, {NUM_CLASSES} classes, torch threads {torch.get_num_threads()}")
    reference = reference_loop(world, scene_name, args.seconds)
    print(f"reference batch-1 A3C worker loop:       {reference:9.1f} env-steps/s")
    auto = str(gcn_dtype("auto")).removeprefix("torch.")
    print(f"gcn_precision auto is {auto} on this CPU (bfloat16 only where it has bf16 units)")
    runs = [("batched trainer, reduced preset as set:", args.episodes, {}),
            ("batched, all weights trained, float32:  ", args.episodes // 4,
             {"train_gcn": True, "gcn_precision": "float32"}),
            ("batched, all weights trained, auto:     ", args.episodes // 4,
             {"train_gcn": True, "gcn_precision": "auto"})]
    for label, episodes, overrides in runs:
        speed = batched(data_dir, cache, scene_name, max(episodes, 200), **overrides)
        print(f"{label}  {speed:9.1f} env-steps/s   ratio {speed / reference:6.1f}x", flush=True)


if __name__ == "__main__":
    main()
