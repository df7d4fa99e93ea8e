"""Training throughput of the paper's baselines on the built-in world, against Target-driven VN.

Trains each network with the ``reduced`` preset (PPO, 64 envs x 32 steps, 4 epochs x 4
minibatches) for a few updates on one built-in train scene, no validation, and prints its
env-steps/s and CPU seconds per PPO update between its first and last update, and the
ratio of its cost per update to Target-driven VN's in the same run (the visual stream and
LSTM all four share: what the rest of each network costs on top of it). SAVN's update
includes its inner steps in collection and their meta-gradient in the replay.

    python benchmarks/bench_train_baselines.py [--updates 4] [--agent tdvn savn]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
from training_marks import rates, update_marks  # noqa: E402

from ditaeval.agents.baselines import BASELINE_AGENTS  # noqa: E402
from ditaeval.train.commands import UNSHAPED_AGENTS  # noqa: E402
from ditaeval.train.config import REDUCED  # noqa: E402
from ditaeval.world.source import World  # noqa: E402


def per_update(agent: str, cache: Path, scene: str, updates: int) -> tuple[float, float]:
    """(env-steps/s, CPU seconds per update) of ``agent``'s trainer between its first and
    last of ``updates + 1`` updates."""
    config = REDUCED.with_overrides(total_episodes=10**9, val_interval_episodes=10**9, val_per_scene=1,
                                    parent_shaping=agent not in UNSHAPED_AGENTS)
    return rates(update_marks(updates, agent=agent, config=config, cache_dir=cache, train_scenes=[scene],
                              val_scenes=[scene]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=4, help="timed PPO updates per network")
    parser.add_argument("--agent", nargs="+", default=list(BASELINE_AGENTS), choices=list(BASELINE_AGENTS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    cache = Path(os.environ.get("DITAEVAL_CACHE") or tempfile.mkdtemp(prefix="bench-train-baselines-"))
    world = World.open(None, cache)
    scene = world.scene_names("train")[0]
    world.load(scene)
    agents = ["tdvn"] + [agent for agent in args.agent if agent != "tdvn"]
    print(f"built-in {scene}, reduced preset, {args.updates} timed updates each, torch threads "
          f"{torch.get_num_threads()}")
    reference = None
    for agent in agents:
        speed, cpu = per_update(agent, cache, scene, args.updates)
        reference = reference or cpu
        print(f"{agent:12s} {speed:8.1f} env-steps/s  {cpu:7.2f} CPU s per update  "
              f"{cpu / reference:6.1f}x TD-VN's cost", flush=True)


if __name__ == "__main__":
    main()
