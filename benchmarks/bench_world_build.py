"""Built-in world build speed, cached-load speed, and JSON parse vs cached load.

Prints: cold build of a split into a fresh cache (``world build`` with --jobs), per
scene build seconds, the second (cached) run, the time to load one built scene from the
binary cache, and for the real FloorPlan227 (when present beside the repo) the time of
``parse_scene`` (JSON) vs ``load_scene`` (cache) and their ratio.

    OMP_NUM_THREADS=1 python benchmarks/bench_world_build.py --split test   # --jobs: one per CPU
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from ditaeval.world.build import build_builtin, default_jobs  # noqa: E402
from ditaeval.world.builtin.generate import build_scene  # noqa: E402
from ditaeval.world.cache import load_scene  # noqa: E402
from ditaeval.world.offline import parse_scene  # noqa: E402
from ditaeval.world.source import World  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "thor_v1_offline_data" / "FloorPlan227"


def best_of(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="test")
    parser.add_argument("--jobs", type=int, default=default_jobs(), help="build processes (default: one per CPU)")
    parser.add_argument("--scenes", nargs="*", default=None, help="only these scenes")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="ditaeval-bench-") as cache:
        world = World.open(None, cache, 0)
        names = world.scene_names(args.split, args.scenes)
        start, cpu = time.perf_counter(), time.process_time()
        seconds = build_builtin(world, names, args.jobs, progress=False)
        cold = time.perf_counter() - start
        print(f"cold build: {len(names)} scenes ({args.split}), --jobs {args.jobs}: {cold:.1f} s wall "
              f"({cold / len(names):.2f} s per scene; budget 60 s for the 40 test scenes)")
        for name in names:
            scene = world.load(name)
            print(f"  {name:14s} {seconds[name]:6.2f} s  {scene.num_states:5d} states  "
                  f"{len(scene.grid_xyz):4d} points")
        print(f"per scene build: median {statistics.median(seconds.values()):.2f} s, "
              f"max {max(seconds.values()):.2f} s (parent process CPU {time.process_time() - cpu:.1f} s)")
        size = sum(p.stat().st_size for p in Path(world.root).rglob("*") if p.is_file())
        print(f"folder size: {size / 1e6:.0f} MB ({size / 1e6 / len(names):.1f} MB per scene)")

        again = World.open(None, cache, 0)
        start = time.perf_counter()
        cached = build_builtin(again, names, args.jobs, progress=False)
        print(f"second run (cache hit): {time.perf_counter() - start:.2f} s, "
              f"{sum(1 for s in cached.values() if s == 0)}/{len(names)} cached")
        folder = world.scene_folder(names[0])
        load = best_of(lambda: load_scene(folder, cache), 5)
        print(f"cached load of {names[0]}: {load * 1000:.1f} ms (budget 100 ms)")

        one = best_of(lambda: build_scene(names[0], 0), 1)
        print(f"single-process build of {names[0]} in memory: {one:.2f} s")

        if REFERENCE.is_dir():
            load_scene(REFERENCE, cache)  # fill the cache
            parse = best_of(lambda: parse_scene(REFERENCE), 3)
            cached_load = best_of(lambda: load_scene(REFERENCE, cache), 5)
            print(f"FloorPlan227: parse_scene (JSON) {parse * 1000:.0f} ms, load_scene (cache) "
                  f"{cached_load * 1000:.1f} ms, ratio {parse / cached_load:.1f}x")
        else:
            print(f"FloorPlan227 not found at {REFERENCE}: JSON-vs-cache ratio skipped")


if __name__ == "__main__":
    main()
