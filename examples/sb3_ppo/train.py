"""Train PPO (Stable-Baselines3) on ditaeval's gymnasium environment and save it.

    python -m examples.sb3_ppo.train --data-dir DIR --scenes FloorPlan231 --timesteps 512 --out ppo.zip

The policy reads the environment's observation (``ditaeval.gym``: target, boxes, frame
features, previous action, failed) and is evaluated like any agent by the plug-in
``examples.sb3_ppo.agent:make_agent`` (``ditaeval run ... --policy ppo.zip``).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def train(out: Path, timesteps: int, seed: int = 0, n_steps: int = 256, **env_options) -> dict:
    """PPO for ``timesteps`` steps on ``NavigationEnv(**env_options)``, saved to ``out``
    (a .zip); returns the steps taken, the episodes finished and their mean return."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor

    from ditaeval.gym import NavigationEnv

    env = Monitor(NavigationEnv(seed=seed, **env_options))
    model = PPO("MultiInputPolicy", env, n_steps=n_steps, batch_size=64, n_epochs=4, seed=seed,
                device="cpu", verbose=0)
    model.learn(total_timesteps=timesteps)
    model.save(out)
    returns = env.get_episode_rewards()
    return {"steps": model.num_timesteps, "episodes": len(returns),
            "mean_return": sum(returns) / len(returns) if returns else float("nan")}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=None, help="a thor_v1_offline_data folder (default: the built-in world)")
    parser.add_argument("--split", default="train")
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (instead of --split)")
    parser.add_argument("--timesteps", type=int, default=2048)
    parser.add_argument("--n-steps", type=int, default=256, help="PPO rollout length")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("ppo.zip"))
    args = parser.parse_args(argv)
    scenes = args.scenes.split(",") if args.scenes else None
    result = train(args.out, args.timesteps, args.seed, args.n_steps, data_dir=args.data_dir,
                   split=None if scenes else args.split, scenes=scenes)
    print(f"trained PPO for {result['steps']} steps ({result['episodes']} episodes, mean return "
          f"{result['mean_return']:.2f}); saved {args.out}")


if __name__ == "__main__":
    main()
