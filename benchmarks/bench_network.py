"""Steps/s of MJOLNIR-o: the literal batch-1 reference forward vs the fast batched forward.

    OMP_NUM_THREADS=1 python benchmarks/bench_network.py [--batch 256] [--seconds 3]

Inputs are real observations of FloorPlan227 when the sample lies beside the repo (states
of random walks, so detection patterns repeat as in an evaluation), else random binary
detections with the same pattern count. Prints, per mode, ms per call and steps/s, and
the ratio of the fast modes to the reference:

- reference: ``forward_reference`` at batch 1 (the original's per-state computation);
- fast, no cache: ``forward`` at batch B in train mode (dedupe of identical rows only);
- fast, eval cached: ``forward`` at batch B, eval + no_grad, GCN cache warm;
- agent step: ``build_agent("mjolnir-o").act`` at batch B (encoding + forward + sampling).

Wall and CPU time per call are both printed (CPU time is steadier on a shared machine).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.mjolnir.embeddings import builtin_embeddings
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO
from ditaeval.world.classes import CLASS_INDEX

REFERENCE_SCENE = (Path(__file__).resolve().parents[2] / "shared" / "reference" / "thor_v1_offline_data"
                   / "FloorPlan227")


def timed(function, seconds: float) -> tuple[float, float]:
    """Mean wall and CPU seconds per call over at least ``seconds`` of calls (after one
    warm-up call). CPU time is the steadier figure on a shared machine."""
    function()
    calls, start, cpu_start = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        function()
        calls += 1
    return (time.perf_counter() - start) / calls, (time.process_time() - cpu_start) / calls


def random_walks(scene, batch: int, steps: int, seed: int) -> np.ndarray:
    """int64 [steps, batch] states of uniform random walks from random horizon-0 starts."""
    rng = np.random.default_rng(seed)
    states = rng.choice(np.flatnonzero(scene.state_horizon == 0), batch)
    out = np.empty((steps, batch), dtype=np.int64)
    for t in range(steps):
        out[t] = states
        states = scene.next_state[states, rng.integers(0, 5, batch)].astype(np.int64)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--steps", type=int, default=64, help="distinct walk steps cycled through")
    parser.add_argument("--embed-dim", type=int, default=None,
                        help="random class embeddings of this width (default: the built-in ones)")
    args = parser.parse_args()

    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    embeddings = builtin_embeddings()
    if args.embed_dim is not None:
        embeddings = rng.standard_normal((len(embeddings), args.embed_dim)).astype(np.float32)
    adjacency = (rng.random((len(embeddings),) * 2) < 0.05).astype(np.float32)
    model = MjolnirO(MjolnirConfig(embed_dim=embeddings.shape[1]), embeddings, adjacency)
    encoder = ObservationEncoder(embeddings, "largest")
    b = args.batch
    scene = None
    if (REFERENCE_SCENE / "graph.json").is_file():
        import tempfile

        from ditaeval.world.cache import load_scene

        scene = load_scene(REFERENCE_SCENE, Path(tempfile.mkdtemp(prefix="bench-cache-")))
        walks = random_walks(scene, b, args.steps, seed=1)
        target = np.full(b, CLASS_INDEX["Television"])
        detections = [torch.from_numpy(encoder.detection(scene, s)) for s in walks]
        contexts = [torch.from_numpy(encoder.context(scene, s, target)) for s in walks]
        source = f"FloorPlan227 random walks ({len(np.unique(scene.detected[walks.ravel()], axis=0))} "\
                 f"detection patterns)"
    else:
        patterns = (torch.rand(400, model.config.num_classes) < 0.08).float()
        detections = [patterns[torch.randint(0, 400, (b,))] for _ in range(args.steps)]
        contexts = [torch.rand(b, model.config.num_classes, 5) for _ in range(args.steps)]
        source = "random detections (400 patterns)"
    probs = torch.softmax(torch.randn(b, 6), 1)
    hidden = model.initial_state(b)
    print(f"MJOLNIR-o N={model.config.num_classes} E={model.config.embed_dim} "
          f"LSTM {model.config.lstm_input}->{model.config.hidden_size}; inputs: {source}; "
          f"torch {torch.__version__}, {torch.get_num_threads()} thread(s)")

    counter = {"i": 0}

    def next_inputs():
        i = counter["i"] = (counter["i"] + 1) % len(detections)
        return detections[i], contexts[i]

    model.eval()
    with torch.no_grad():
        def reference():
            d, c = next_inputs()
            model.forward_reference(d[:1], c[:1], probs[:1], (hidden[0][:1], hidden[1][:1]))

        reference_s = timed(reference, args.seconds)

        def fast_cached():
            d, c = next_inputs()
            model(d, c, probs, hidden)

        for d, c in zip(detections, contexts, strict=True):  # warm the pattern cache
            model(d, c, probs, hidden)
        cached_s = timed(fast_cached, args.seconds)
    model.train()
    with torch.no_grad():
        def fast_uncached():
            d, c = next_inputs()
            model(d, c, probs, hidden)

        uncached_s = timed(fast_uncached, args.seconds)
    model.eval()

    rows = [("reference forward, batch 1", reference_s, 1),
            (f"fast forward, batch {b}, no cache (train mode)", uncached_s, b),
            (f"fast forward, batch {b}, eval cached", cached_s, b)]
    if scene is not None:
        from ditaeval.agents.registry import build_agent
        from ditaeval.world.episodes import scene_episodes

        agent = build_agent("mjolnir-o", b, policy=model)
        specs = scene_episodes(scene, 8, seed=0)
        agent.reset(np.arange(b), [specs[i % len(specs)] for i in range(b)], [scene] * b)
        slots = np.arange(b)
        uniforms = np.random.default_rng(2).random((b, 3))

        def agent_step():
            i = counter["i"] = (counter["i"] + 1) % len(walks)
            agent.act(slots, walks[i], uniforms)

        rows.append((f"mjolnir-o agent act, batch {b} (encode + forward + sample)",
                     timed(agent_step, args.seconds), b))
    if os.name == "posix":
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    reference_wall, reference_cpu = rows[0][1]
    print(f"{'':58s} {'wall ms/call':>12s} {'steps/s':>9s} {'ratio':>7s} {'CPU ms/call':>12s} "
          f"{'steps/s':>9s} {'ratio':>7s}")
    for label, (wall, cpu), batch in rows:
        print(f"{label:58s} {wall * 1000:12.2f} {batch / wall:9.0f} {reference_wall * batch / wall:6.1f}x "
              f"{cpu * 1000:12.2f} {batch / cpu:9.0f} {reference_cpu * batch / cpu:6.1f}x")


if __name__ == "__main__":
    main()
