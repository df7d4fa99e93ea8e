"""Batched runner vs the one-episode-at-a-time reference evaluator, in episodes/s.

The reference (``evaluate_episodes_reference``) runs one episode at a time with batch-1
forward passes, as the original runners do. It is slow, so by default it runs on an evenly
spread subset of the episodes (``--reference-episodes``; 0 = all of them) and its time for
the whole set is extrapolated from its measured steps/s and the number of steps the
batched runner took on the whole set (both runners take the same steps: the benchmark
checks that they agree on the shared episodes). Scenes are loaded before timing (warm
world cache).

    python benchmarks/bench_evaluate.py                      # dita, mjolnir-o, the baselines; built-in, test
    python benchmarks/bench_evaluate.py --agent dita --jobs 2   # and on two processes
    python benchmarks/bench_evaluate.py --agent mjolnir-o \
        --data-dir ../shared/reference/thor_v1_offline_data --per-scene 1000
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import torch

from ditaeval.agents.baselines import BASELINE_AGENTS
from ditaeval.agents.registry import make_agent, resolve_checkpoints
from ditaeval.evaluate.processes import AgentRecipe, evaluate_in_processes
from ditaeval.evaluate.rollout import (
    evaluate_episodes,
    evaluate_episodes_reference,
    record_line,
)
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.source import World


def agreement(reference: list[dict], batched: list[dict]) -> tuple[bool, float]:
    """(same actions and outcomes, largest p_lambda difference) on the shared episodes."""
    same, largest = True, 0.0
    for a, b in zip(reference, batched, strict=True):
        same &= [s["action"] for s in a["steps"]] == [s["action"] for s in b["steps"]]
        same &= a["success"] == b["success"]
        for s, t in zip(a["steps"], b["steps"], strict=False):
            if s["p_lambda"] is not None and t["p_lambda"] is not None:
                largest = max(largest, abs(s["p_lambda"] - t["p_lambda"]))
    return same, largest


def timed(function):
    """(result, wall seconds, this process's CPU seconds) of ``function()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = function()
    return result, time.perf_counter() - wall, time.process_time() - cpu


def bench_agent(name: str, world: World, specs: list, args) -> None:
    """Time the batched runner and the reference for one agent and print the figures."""
    checkpoints = resolve_checkpoints(name, args.policy, args.judge)
    print(f"{name} on {len(specs)} {args.split} episodes of {world.describe_short()}, "
          f"torch threads {torch.get_num_threads()}")
    agent = make_agent(name, min(args.batch_size, len(specs)), checkpoints, 1.5)
    batched, batched_seconds, batched_cpu = timed(lambda: evaluate_episodes(world, specs, agent, args.batch_size))
    total_steps = sum(r["length"] for r in batched)
    spread = None
    if args.jobs > 1:  # ditaeval run's default on a multi-core machine
        recipe = AgentRecipe(name, checkpoints, 1.5, args.data_dir, world.cache_dir, world.world_seed or 0)
        records, spread_seconds, _ = timed(lambda: evaluate_in_processes(
            world, agent, recipe, specs, args.batch_size, args.jobs))
        spread = (spread_seconds, [record_line(r) for r in records] == [record_line(r) for r in batched])

    count = len(specs) if args.reference_episodes <= 0 else min(args.reference_episodes, len(specs))
    stride = len(specs) / count
    picked = [int(i * stride) for i in range(count)]
    subset = [specs[i] for i in picked]
    reference_agent = make_agent(name, 1, checkpoints, 1.5)
    networked = hasattr(reference_agent, "use_literal_networks")
    if networked and args.reference_network == "literal":
        reference_agent.use_literal_networks()  # no tables, no folded weights, row by row
    reference, reference_seconds, reference_cpu = timed(
        lambda: evaluate_episodes_reference(world, subset, reference_agent))
    reference_steps = sum(r["length"] for r in reference)
    same, largest = agreement(reference, [batched[i] for i in picked])

    reference_steps_per_s = reference_steps / reference_seconds
    reference_full_seconds = total_steps / reference_steps_per_s
    batched_rate = len(specs) / batched_seconds
    reference_rate = len(specs) / reference_full_seconds
    measured = "measured" if count == len(specs) else (
        f"extrapolated from {count} evenly spread episodes ({reference_steps} steps, "
        f"{reference_seconds:.1f} s) at {reference_steps_per_s:.0f} steps/s")
    print(f"batched (B={args.batch_size}): {len(specs)} episodes, {total_steps} steps in "
          f"{batched_seconds:.2f} s = {batched_rate:.1f} episodes/s ({total_steps / batched_seconds:.0f} steps/s)")
    network = f", {args.reference_network} networks" if networked else ""
    print(f"reference (one episode at a time, batch 1{network}): {reference_full_seconds:.1f} s for the same "
          f"{len(specs)} episodes = {reference_rate:.2f} episodes/s ({measured})")
    print(f"{name} ratio batched / reference: {batched_rate / reference_rate:.1f}x")
    if spread is not None:
        spread_seconds, identical = spread
        print(f"batched on {args.jobs} processes (episodes dealt round-robin, spawn included): "
              f"{spread_seconds:.2f} s, ratio {reference_full_seconds / spread_seconds:.1f}x against the "
              f"one-process reference; records {'identical' if identical else 'DIFFERENT'} to one process's")
    # On a shared machine the wall ratio moves with the other load; CPU seconds of this
    # process (one torch thread) move less.
    cpu_ratio = (reference_cpu / reference_steps * total_steps) / batched_cpu
    print(f"{name} ratio in process CPU seconds: {cpu_ratio:.1f}x ({batched_cpu:.2f} s batched, "
          f"{reference_cpu:.1f} s reference for {reference_steps} steps)")
    print(f"agreement on the {count} shared episodes: actions and outcomes "
          f"{'identical' if same else 'DIFFERENT'}, max |p_lambda difference| {largest:.1e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agent", nargs="+", default=["dita", "mjolnir-o", *BASELINE_AGENTS],
                        help="agents, each timed in turn")
    parser.add_argument("--policy", type=Path)
    parser.add_argument("--judge", type=Path)
    parser.add_argument("--data-dir", type=Path)
    parser.add_argument("--split", default="test")
    parser.add_argument("--per-scene", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--reference-episodes", type=int, default=50,
                        help="episodes the slow reference runs (spread evenly); 0 = all")
    parser.add_argument("--jobs", type=int, default=1,
                        help="also time the batched runner on this many processes (ditaeval run --jobs)")
    parser.add_argument("--reference-network", choices=("literal", "fast"), default="literal",
                        help="the reference's networks: as written (MjolnirO.forward_reference row "
                             "by row, the judge on every detected row; as the original) or the fast path")
    args = parser.parse_args()

    world = World.open(args.data_dir)
    names = world.scene_names(args.split)
    specs = sample_episodes(world, names, args.per_scene, args.seed)
    for name in names:
        world.load(name)
    for name in args.agent:
        bench_agent(name, world, specs, args)
    print(f"peak memory (max RSS): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
