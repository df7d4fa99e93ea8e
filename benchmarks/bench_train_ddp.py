"""Training throughput on 1 and on N processes (torch.distributed, gloo, this machine's CPUs).

Prints env-steps/s of the same training (a preset, shortened to ``--episodes``, no
validation before the last update) on each process count, measured on rank 0 between its
first and last update (the start-up, the first rollout's tables and the final validation
are left out), and the speed-up over one process. Each process runs torch on one thread.

Usage: ``python benchmarks/bench_train_ddp.py [--processes 1,2] [--preset reduced]
[--episodes 400]``. Trains on the built-in FloorPlan1 (validates on FloorPlan31).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from ditaeval.train.config import preset  # noqa: E402
from ditaeval.train.distributed import launched_rank, run_processes  # noqa: E402
from ditaeval.train.state import TrainOptions  # noqa: E402
from ditaeval.train.trainer import train  # noqa: E402


def timed_training(job: tuple[TrainOptions, Path]) -> None:
    """Train; rank 0 writes its (time, env steps) after every update to ``marks``."""
    options, marks = job
    seen: list[tuple[float, int]] = []

    def progress(event: dict) -> None:
        if "env_steps" in event:
            seen.append((time.perf_counter(), event["env_steps"]))

    train(options, progress if launched_rank() == 0 else None)
    if launched_rank() == 0:
        marks.write_text(json.dumps(seen))


def steps_per_second(processes: int, options: TrainOptions, folder: Path) -> tuple[float, int]:
    """env-steps/s between the first and the last update, and the number of updates."""
    marks = folder / f"marks-{processes}.json"
    if processes == 1:
        timed_training((options, marks))
    else:
        run_processes(processes, timed_training, (options, marks), "cpu")
    seen = json.loads(marks.read_text())
    (t0, s0), (t1, s1) = seen[0], seen[-1]
    return (s1 - s0) / (t1 - t0), len(seen)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", default="1,2", help="comma-separated process counts")
    parser.add_argument("--preset", default="reduced")
    parser.add_argument("--episodes", type=int, default=400, help="training episodes of each run")
    args = parser.parse_args()
    config = preset(args.preset).with_overrides(total_episodes=args.episodes, val_interval_episodes=10**9,
                                                val_per_scene=1)
    cache = Path(os.environ.get("DITAEVAL_CACHE") or tempfile.mkdtemp(prefix="bench-train-ddp-"))
    print(f"preset {args.preset}: {config.num_envs} envs, rollout {config.rollout_steps}, {config.algorithm}, "
          f"{args.episodes} episodes; built-in FloorPlan1; {os.cpu_count()} CPUs")
    base = None
    with tempfile.TemporaryDirectory() as folder:
        for processes in [int(n) for n in args.processes.split(",")]:
            options = TrainOptions(agent="mjolnir-o", config=config, out=Path(folder) / f"run-{processes}",
                                   cache_dir=cache, train_scenes=["FloorPlan1"], val_scenes=["FloorPlan31"],
                                   command="bench")
            speed, updates = steps_per_second(processes, options, Path(folder))
            base = base or speed
            print(f"{processes} process(es): {speed:8.1f} env-steps/s over {updates} updates, "
                  f"speed-up {speed / base:4.2f}x", flush=True)


if __name__ == "__main__":
    main()
