"""Batched, seeded, resumable evaluation: episodes in, episode records and run files out.

``evaluate_episodes`` runs B slots side by side. Free slots take the next episodes in id
order; every step makes one ``agent.act`` call for all running slots and advances them
with one lookup in the stacked transition tables of their scenes. Each episode draws its
uniforms from its own stream, ``default_rng(spec.seed).random((max_steps, 3))``, so its
actions do not depend on the batch it ran in. Finished episodes wait in a buffer and
leave in id order, so the records (and files) are the same for every batch size.

``run`` wraps it with the run folder of docs/ARCHITECTURE.md: ``manifest.json`` first,
``episodes.jsonl`` appended per finished episode, then ``summary.json``, ``tables.md``
and ``tables.csv``. ``--resume`` verifies the manifest, skips finished episodes and
continues, so the final files equal those of an uninterrupted run.
"""

from __future__ import annotations

import functools
import json
import math
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

import ditaeval
from ditaeval.agents.base import DECISIONS, UNIFORMS_PER_STEP, Agent
from ditaeval.errors import DitaevalError
from ditaeval.io import (
    append_line,
    atomic_write_json,
    atomic_write_text,
    read_jsonl,
    sha256_bytes,
    sha256_file,
)
from ditaeval.world.classes import CLASS_INDEX, split_scene_names
from ditaeval.world.episodes import DEFAULT_PER_SCENE, EpisodeSpec, sample_episodes
from ditaeval.world.scene import DONE, NUM_ACTIONS, Scene
from ditaeval.world.source import World

DIGITS = 6  # probabilities in records
RUN_FILES = ("episodes.jsonl", "summary.json", "tables.md", "tables.csv", "manifest.json")


# -- episode records ----------------------------------------------------------------------------
def _probability(value: float) -> float | None:
    return None if math.isnan(value) else round(value, DIGITS)


def episode_record(spec: EpisodeSpec, agent_name: str, scene: Scene, states: np.ndarray,
                   actions: np.ndarray, p_lambda: np.ndarray, p_d: np.ndarray,
                   decisions: np.ndarray, policy_actions: np.ndarray, detected: np.ndarray,
                   visible: np.ndarray, final_state: int) -> dict:
    """The episode record of docs/ARCHITECTURE.md from per-step arrays of length ``length``.

    states: state ids before each action; the episode succeeded iff its last action is
    Done and the target was visible at that state.
    """
    keys = scene.state_keys
    length = len(actions)
    ended_by_done = length > 0 and int(actions[-1]) == DONE
    success = bool(ended_by_done and visible[-1])
    steps = [
        {"t": t, "state": keys[s], "action": a, "p_lambda": _probability(pl),
         "p_d": _probability(pd), "decision": DECISIONS[d], "policy_action": pa,
         "detected": det, "visible": vis}
        for t, (s, a, pl, pd, d, pa, det, vis) in enumerate(zip(
            states.tolist(), actions.tolist(), p_lambda.tolist(), p_d.tolist(),
            decisions.tolist(), policy_actions.tolist(), detected.tolist(), visible.tolist(),
            strict=True))
    ]
    optimal = spec.optimal_length
    return {
        "id": spec.id, "key": spec.key, "scene": spec.scene, "room": spec.room,
        "target": spec.target, "index": spec.index, "start": spec.start,
        "optimal_length": optimal, "max_steps": spec.max_steps, "seed": spec.seed,
        "agent": agent_name, "steps": steps, "final_state": keys[int(final_state)],
        "success": success, "length": length,
        "spl": round(float(success) * optimal / max(length, optimal), DIGITS),
        "ended_by": "done" if ended_by_done else "max_steps",
    }


def record_line(record: dict) -> str:
    """One line of ``episodes.jsonl`` (keys in schema order, compact separators)."""
    return json.dumps(record, ensure_ascii=False, separators=(",", ":"))


def episode_uniforms(spec: EpisodeSpec) -> np.ndarray:
    """float64 [max_steps, 3]: the episode's own draws (see ``agents.base``)."""
    return np.random.default_rng(spec.seed).random((spec.max_steps, UNIFORMS_PER_STEP))


# -- the batched runner -------------------------------------------------------------------------
class _StackedScenes:
    """The scenes of a run, their per-state tables concatenated (global id = offset + local)."""

    def __init__(self, scenes: dict[str, Scene]):
        self.names = list(scenes)
        self.scenes = [scenes[name] for name in self.names]
        self.index = {name: i for i, name in enumerate(self.names)}
        sizes = [scene.num_states for scene in self.scenes]
        self.offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.next_state = np.concatenate([s.next_state for s in self.scenes]).astype(np.int64)
        self.detected = np.concatenate([s.detected for s in self.scenes])
        self.visible = np.concatenate([s.visible_class for s in self.scenes])


def _one_torch_thread(function):
    """Run an evaluation on one torch thread (``agents.agents.one_thread``), set once for
    the whole loop rather than per network call, so batch-1 loops pay no thread switching.
    Agents without torch (random, oracle) never load it, and then nothing is set."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        if "torch" not in sys.modules:
            return function(*args, **kwargs)
        from ditaeval.agents.agents import one_thread

        with one_thread():
            return function(*args, **kwargs)

    return wrapper


@_one_torch_thread
def evaluate_episodes(world: World, specs: list[EpisodeSpec], agent: Agent, batch_size: int,
                      on_record: Callable[[dict], None] | None = None) -> list[dict]:
    """Run ``specs`` with ``agent`` in ``batch_size`` slots; return their records in order.

    ``specs`` must be in increasing id order (any subset, e.g. the unfinished part of a
    run). ``on_record(record)`` is called for each record as soon as it and every earlier
    one are finished, i.e. in the order of ``specs`` whatever the completion order.
    ``agent`` must have been built for at least ``batch_size`` slots.
    """
    if batch_size < 1:
        raise DitaevalError(f"--batch-size must be at least 1 (got {batch_size})")
    ids = [spec.id for spec in specs]
    if any(b <= a for a, b in zip(ids, ids[1:], strict=False)):
        raise ValueError("specs must be in increasing id order")
    if not specs:
        return []
    stack = _StackedScenes({name: world.load(name) for name in dict.fromkeys(s.scene for s in specs)})
    slots = min(batch_size, len(specs))
    horizon = max(spec.max_steps for spec in specs)

    episode = np.full(slots, -1, dtype=np.int64)  # position in specs, -1 = free
    state = np.zeros(slots, dtype=np.int64)  # local state id
    offset = np.zeros(slots, dtype=np.int64)  # the slot's scene offset in the stack
    target = np.zeros(slots, dtype=np.int64)
    step = np.zeros(slots, dtype=np.int64)
    max_steps = np.zeros(slots, dtype=np.int64)
    uniforms = np.zeros((slots, horizon, UNIFORMS_PER_STEP))
    # Per-slot traces of the running episode, one column per step.
    trace_state = np.zeros((slots, horizon), dtype=np.int64)
    trace_action = np.zeros((slots, horizon), dtype=np.int64)
    trace_p_lambda = np.zeros((slots, horizon))
    trace_p_d = np.zeros((slots, horizon))
    trace_decision = np.zeros((slots, horizon), dtype=np.int64)
    trace_policy_action = np.zeros((slots, horizon), dtype=np.int64)
    trace_detected = np.zeros((slots, horizon), dtype=bool)
    trace_visible = np.zeros((slots, horizon), dtype=bool)

    records: list[dict | None] = [None] * len(specs)
    next_spec = 0
    next_emit = 0
    while next_emit < len(specs):
        free = np.flatnonzero(episode < 0)
        if len(free) and next_spec < len(specs):
            take = free[: len(specs) - next_spec]
            chunk = specs[next_spec: next_spec + len(take)]
            chunk_scenes = []
            for slot, position, spec in zip(take.tolist(), range(next_spec, next_spec + len(take)),
                                            chunk, strict=True):
                scene_index = stack.index[spec.scene]
                scene = stack.scenes[scene_index]
                chunk_scenes.append(scene)
                episode[slot] = position
                state[slot] = scene.state_id(spec.start)
                offset[slot] = stack.offset[scene_index]
                target[slot] = CLASS_INDEX[spec.target]
                step[slot] = 0
                max_steps[slot] = spec.max_steps
                uniforms[slot, : spec.max_steps] = episode_uniforms(spec)
            agent.reset(take, chunk, chunk_scenes)
            next_spec += len(take)

        running = np.flatnonzero(episode >= 0)
        t = step[running]
        local = state[running]
        result = agent.act(running, local, uniforms[running, t])
        action = np.asarray(result.action, dtype=np.int64)
        if action.min() < 0 or action.max() >= NUM_ACTIONS:
            raise ValueError(f"agent {agent.name} returned an action outside 0..{NUM_ACTIONS - 1}")
        state_global = local + offset[running]
        visible = stack.visible[state_global, target[running]]
        trace_state[running, t] = local
        trace_action[running, t] = action
        trace_p_lambda[running, t] = result.p_lambda
        trace_p_d[running, t] = result.p_d
        trace_decision[running, t] = result.decision
        trace_policy_action[running, t] = result.policy_action
        trace_detected[running, t] = stack.detected[state_global, target[running]]
        trace_visible[running, t] = visible
        state[running] = stack.next_state[state_global, action]
        step[running] = t + 1
        finished = running[(action == DONE) | (t + 1 >= max_steps[running])]

        for slot in finished.tolist():
            position = int(episode[slot])
            spec = specs[position]
            n = int(step[slot])
            records[position] = episode_record(
                spec, agent.name, stack.scenes[stack.index[spec.scene]],
                trace_state[slot, :n], trace_action[slot, :n], trace_p_lambda[slot, :n],
                trace_p_d[slot, :n], trace_decision[slot, :n], trace_policy_action[slot, :n],
                trace_detected[slot, :n], trace_visible[slot, :n], final_state=int(state[slot]))
            episode[slot] = -1
        while next_emit < len(specs) and records[next_emit] is not None:
            if on_record is not None:
                on_record(records[next_emit])
            next_emit += 1
    return records


@_one_torch_thread
def evaluate_episodes_reference(world: World, specs: list[EpisodeSpec], agent: Agent,
                                on_record: Callable[[dict], None] | None = None) -> list[dict]:
    """The plain evaluator: one episode at a time, one slot, batch-1 calls (as the original
    runners do). Slow; the benchmark's baseline and the test oracle of ``evaluate_episodes``."""
    records = []
    slot = np.zeros(1, dtype=np.int64)
    for spec in specs:
        scene = world.load(spec.scene)
        target = CLASS_INDEX[spec.target]
        uniforms = episode_uniforms(spec)
        agent.reset(slot, [spec], [scene])
        current = scene.state_id(spec.start)
        columns = {name: [] for name in ("state", "action", "p_lambda", "p_d", "decision",
                                         "policy_action", "detected", "visible")}
        for t in range(spec.max_steps):
            result = agent.act(slot, np.array([current]), uniforms[t: t + 1])
            action = int(result.action[0])
            for name, value in (("state", current), ("action", action),
                                ("p_lambda", float(result.p_lambda[0])),
                                ("p_d", float(result.p_d[0])),
                                ("decision", int(result.decision[0])),
                                ("policy_action", int(result.policy_action[0])),
                                ("detected", bool(scene.detected[current, target])),
                                ("visible", bool(scene.visible_class[current, target]))):
                columns[name].append(value)
            current = int(scene.next_state[current, action])
            if action == DONE:
                break
        arrays = {name: np.asarray(values) for name, values in columns.items()}
        record = episode_record(spec, agent.name, scene, arrays["state"], arrays["action"],
                                arrays["p_lambda"], arrays["p_d"], arrays["decision"],
                                arrays["policy_action"], arrays["detected"], arrays["visible"],
                                final_state=current)
        if on_record is not None:
            on_record(record)
        records.append(record)
    return records


# -- agents and checkpoints ---------------------------------------------------------------------
AGENT_NAMES = ("dita", "mjolnir-o", "mjolnir-o+oracle-stop", "random", "oracle")
# Checkpoints each agent loads by default, relative to the checkpoints folder.
DEFAULT_CHECKPOINTS: dict[str, dict[str, str]] = {
    "dita": {"policy": "dita/policy.safetensors", "judge": "dita/judge.safetensors"},
    "mjolnir-o": {"policy": "mjolnir-o/policy.safetensors"},
    "mjolnir-o+oracle-stop": {"policy": "mjolnir-o/policy.safetensors"},
    "random": {},
    "oracle": {},
}
FRAME_FEATURE_AGENTS = ("dita",)  # the judge reads the frame feature map
TRAIN_HINT = {"dita": "ditaeval train --agent dita --preset reduced --out checkpoints/dita",
              "mjolnir-o": "ditaeval train --agent mjolnir-o --preset reduced "
                           "--out checkpoints/mjolnir-o"}


def checkpoint_roots() -> list[Path]:
    """Where shipped checkpoints are looked up: the repository's, then the CWD's."""
    return [Path(ditaeval.__file__).resolve().parents[1] / "checkpoints", Path.cwd() / "checkpoints"]


def resolve_checkpoints(agent: str, policy: Path | None = None,
                        judge: Path | None = None) -> dict[str, Path]:
    """The checkpoint files the agent needs: the given paths, else the shipped ones."""
    if agent not in AGENT_NAMES:
        raise DitaevalError(f"unknown agent {agent!r}: use one of {', '.join(AGENT_NAMES)}")
    needed = DEFAULT_CHECKPOINTS[agent]
    given = {"policy": policy, "judge": judge}
    extra = [kind for kind, path in given.items() if path is not None and kind not in needed]
    if extra:
        raise DitaevalError(f"--{extra[0]} does not apply to agent {agent} "
                            f"(it uses {', '.join(needed) or 'no checkpoint'})")
    resolved = {}
    for kind, relative in needed.items():
        if given[kind] is not None:
            path = Path(given[kind])
            if not path.is_file():
                raise DitaevalError(f"{path}: no such {kind} checkpoint")
        else:
            candidates = [root / relative for root in checkpoint_roots()]
            path = next((c for c in candidates if c.is_file()), None)
            if path is None:
                folder = relative.split("/")[0]
                raise DitaevalError(
                    f"no {kind} checkpoint checkpoints/{relative} for agent {agent}; make it with "
                    f"`{TRAIN_HINT[folder]}` or pass --{kind} PATH")
        resolved[kind] = path
    return resolved


def make_agent(name: str, num_slots: int, checkpoints: dict[str, Path], threshold: float) -> Agent:
    """The agent ``name`` for ``num_slots`` slots (``agents.agents.build_agent``; torch)."""
    from ditaeval.agents.agents import build_agent

    return build_agent(name, num_slots, policy=checkpoints.get("policy"),
                       judge=checkpoints.get("judge"), threshold=threshold)


def check_frame_features(agent: str, world: World, scene_names: list[str]) -> None:
    if agent not in FRAME_FEATURE_AGENTS:
        return
    lacking = [name for name in scene_names if world.load(name).frame_features is None]
    if lacking:
        others = ", ".join(a for a in AGENT_NAMES if a not in FRAME_FEATURE_AGENTS)
        raise DitaevalError(
            f"agent {agent} cannot run on {world.describe_short()}: its judge needs frame features "
            f"(resnet18_featuremap.hdf5) and {lacking[0]}"
            f"{f' (and {len(lacking) - 1} more)' if len(lacking) > 1 else ''} has none; "
            f"agents that run there: {others}")


# -- run folders --------------------------------------------------------------------------------
@dataclass
class RunConfig:
    """What determines a run's results (compared on ``--resume``)."""

    split: str | None = "test"
    agent: str = "dita"
    threshold: float = 1.5
    scenes: list[str] | None = None  # None: every scene of the split
    per_scene: int = DEFAULT_PER_SCENE
    seed: int = 0
    data_dir: str | None = None  # None: the built-in world
    world_seed: int = 0
    policy: str | None = None  # checkpoint paths; None: the shipped ones
    judge: str | None = None
    bootstrap_resamples: int = 2000
    bootstrap_seed: int = 0


@dataclass
class RunResult:
    """What `run` did: the folder, its summary, episodes in all and new this time, wall seconds."""

    out: Path
    summary: dict
    episodes: int
    new_episodes: int
    seconds: float = 0.0


def default_run_name(config: RunConfig) -> str:
    return f"{config.agent}-{config.split or 'scenes'}-s{config.seed}"


def command_line(config: RunConfig, out: Path, batch_size: int) -> str:
    """The canonical command that makes this run (for the manifest)."""
    parts = ["ditaeval", "run"]
    if config.split:
        parts += ["--split", config.split]
    parts += ["--agent", config.agent]
    for flag, value in (("--policy", config.policy), ("--judge", config.judge),
                        ("--data-dir", config.data_dir)):
        if value is not None:
            parts += [flag, str(value)]
    if config.agent == "dita":
        parts += ["--threshold", f"{config.threshold:g}"]
    for scene in config.scenes or []:
        parts += ["--scenes", scene]
    parts += ["--per-scene", str(config.per_scene), "--seed", str(config.seed)]
    if config.data_dir is None:
        parts += ["--world-seed", str(config.world_seed)]
    parts += ["--batch-size", str(batch_size), "--out", str(out)]
    return " ".join(parts)


def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "ditaeval": ditaeval.__version__}
    for package in ("torch", "numpy"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = "absent"
    return versions


def _fingerprint(config: RunConfig, checkpoints: dict[str, Path], world_info: dict,
                 specs: list[EpisodeSpec]) -> dict:
    """The manifest's ``config``: settings, checkpoint hashes, data and episode hashes."""
    settings = asdict(config)
    for kind in ("policy", "judge", "data_dir"):
        settings.pop(kind)  # paths may move; their content hashes below decide
    settings["checkpoint_sha256"] = {kind: sha256_file(path) for kind, path in checkpoints.items()}
    settings["world"] = {k: v for k, v in world_info.items() if k != "path"}
    settings["episodes"] = len(specs)
    settings["episode_specs_sha256"] = sha256_bytes(
        "\n".join(json.dumps(s.to_json(), sort_keys=True) for s in specs).encode())
    return settings


def _first_difference(old: dict, new: dict, prefix: str = "") -> str | None:
    for key in list(new) + [k for k in old if k not in new]:  # settings before derived hashes
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            found = _first_difference(a, b, f"{prefix}{key}.")
            if found:
                return found
        elif a != b:
            return f"{prefix}{key}: {a!r} there, {b!r} now"
    return None


def _read_finished(path: Path, specs: list[EpisodeSpec]) -> list[dict]:
    """Finished records of an interrupted run; drops a cut last line from the file too."""
    if not path.is_file():
        return []
    text = path.read_text(encoding="utf-8")
    if text and not text.endswith("\n"):  # an append cut short: keep the complete lines only
        atomic_write_text(path, text[: text.rfind("\n") + 1])
    records = read_jsonl(path)
    if len(records) > len(specs):
        raise DitaevalError(f"{path}: holds {len(records)} episodes, the run has {len(specs)}; "
                            f"the folder belongs to another run")
    for record, spec in zip(records, specs, strict=False):
        if record.get("id") != spec.id or record.get("key") != spec.key:
            raise DitaevalError(f"{path}: episode {record.get('id')} does not match this run's "
                                f"episode {spec.id} ({spec.key}); the file is from another run")
    return records


def run(config: RunConfig, out: Path | None = None, resume: bool = False, batch_size: int = 256,
        cache_dir: Path | None = None, progress: bool = True,
        on_record: Callable[[dict], None] | None = None) -> RunResult:
    """Evaluate ``config`` into the run folder ``out`` (default ``runs/<agent>-<split>-s<seed>``).

    ``on_record`` is called after each record is appended (tests use it to interrupt).
    """
    started = time.perf_counter()
    out = Path(out) if out is not None else Path("runs") / default_run_name(config)
    if config.agent not in AGENT_NAMES:
        raise DitaevalError(f"unknown agent {config.agent!r}: use one of {', '.join(AGENT_NAMES)}")
    if batch_size < 1:
        raise DitaevalError(f"--batch-size must be at least 1 (got {batch_size})")
    if config.split is not None:
        split_scene_names(config.split)  # an unknown split is an error even beside --scenes
    world = World.open(config.data_dir, cache_dir, config.world_seed)
    names = world.scene_names(config.split, config.scenes)
    check_frame_features(config.agent, world, names)
    checkpoints = resolve_checkpoints(config.agent, config.policy and Path(config.policy),
                                      config.judge and Path(config.judge))
    specs = sample_episodes(world, names, config.per_scene, config.seed)
    world_info = world.describe(names)
    fingerprint = _fingerprint(config, checkpoints, world_info, specs)

    manifest_path, episodes_path = out / "manifest.json", out / "episodes.jsonl"
    existing = [name for name in RUN_FILES if (out / name).exists()]
    finished: list[dict] = []
    if existing and not resume:
        raise DitaevalError(f"{out} already holds a run ({existing[0]}); pass --resume to finish "
                            f"or check it, or --out for a new folder")
    if existing:
        if not manifest_path.is_file():
            raise DitaevalError(f"{out}: has {existing[0]} but no manifest.json; cannot resume "
                                f"it, use a new --out")
        try:
            old = json.loads(manifest_path.read_text(encoding="utf-8"))["config"]
        except (json.JSONDecodeError, KeyError, TypeError):
            raise DitaevalError(f"{manifest_path}: not a ditaeval run manifest") from None
        difference = _first_difference(old, fingerprint)
        if difference:
            raise DitaevalError(f"{out} holds a run with other settings ({difference}); "
                                f"use another --out, or the same options to resume")
        finished = _read_finished(episodes_path, specs)

    agent = make_agent(config.agent, min(batch_size, max(1, len(specs) - len(finished))),
                       checkpoints, config.threshold)
    _preflight(agent, world, specs)
    if not existing:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(manifest_path, {
            "command": command_line(config, out, batch_size),
            "config": fingerprint,
            "batch_size": batch_size,
            "seeds": {"episodes": config.seed, "world": config.world_seed,
                      "bootstrap": config.bootstrap_seed,
                      "episode_streams": "numpy default_rng(spec.seed).random((max_steps, 3))"},
            "checkpoints": {kind: {"path": str(path), "sha256": fingerprint["checkpoint_sha256"][kind]}
                            for kind, path in checkpoints.items()},
            "world": world_info,
            "scenes": names,
            "versions": _versions(),
        })
        episodes_path.touch()

    remaining = specs[len(finished):]
    display = _Progress(len(specs), len(finished), sum(bool(r["success"]) for r in finished),
                        config.agent, enabled=progress)

    log = _EpisodeLog(episodes_path)

    def write(record: dict) -> None:
        log.add(record)
        display.advance(record["success"])
        if on_record is not None:
            on_record(record)

    new_records: list[dict] = []
    with display:
        try:
            if remaining:
                new_records = evaluate_episodes(world, remaining, agent, batch_size, on_record=write)
        finally:  # also on Ctrl-C or an error: every finished episode reaches the file
            log.flush()
    from ditaeval.evaluate.metrics import summarize, tables_csv, tables_markdown  # pandas, scipy

    records = finished + new_records
    summary = summarize(records, config.bootstrap_resamples, config.bootstrap_seed)
    summary["run"] = {"agent": config.agent, "split": config.split, "seed": config.seed,
                      "scenes": len(names)}
    atomic_write_json(out / "summary.json", summary)
    where = ", ".join(names) if config.scenes or not config.split else config.split
    title = (f"{config.agent} on {where} ({len(records)} episodes, "
             f"seed {config.seed}, {world.describe_short()})")
    atomic_write_text(out / "tables.md", tables_markdown([summary], title))
    atomic_write_text(out / "tables.csv", tables_csv([summary]))
    return RunResult(out=out, summary=summary, episodes=len(records), new_episodes=len(new_records),
                     seconds=time.perf_counter() - started)


def _preflight(agent: Agent, world: World, specs: list[EpisodeSpec]) -> None:
    """Start the first episode of every scene once, so an agent that cannot run on some
    scene (e.g. a judge made for other frame features) fails before any file is written."""
    first_of_scene = {}
    for spec in specs:
        first_of_scene.setdefault(spec.scene, spec)
    for spec in first_of_scene.values():
        agent.reset(np.zeros(1, dtype=np.int64), [spec], [world.load(spec.scene)])


class _EpisodeLog:
    """Appends finished records to ``episodes.jsonl`` in order.

    Lines are written (and fsynced, ``io.append_line``) together at most every
    ``FLUSH_SECONDS`` and on ``flush``: one fsync per episode would cost more than the
    stepping. A hard kill loses at most that much finished work, which ``--resume`` redoes.
    """

    FLUSH_SECONDS = 0.5

    def __init__(self, path: Path):
        self.path = path
        self.pending: list[str] = []
        self.last_flush = time.perf_counter()

    def add(self, record: dict) -> None:
        self.pending.append(record_line(record))
        if time.perf_counter() - self.last_flush >= self.FLUSH_SECONDS:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            append_line(self.path, "\n".join(self.pending))
            self.pending = []
        self.last_flush = time.perf_counter()


class _Progress:
    """A rich progress bar with episodes/s and the running success rate (on stderr)."""

    def __init__(self, total: int, done: int, successes: int, label: str, enabled: bool):
        self.total, self.done, self.successes = total, done, successes
        self.start_done = done
        self.enabled = enabled
        self.label = label
        self._progress = None

    def __enter__(self):
        if self.enabled:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self._started = time.perf_counter()
            self._progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                      MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
                                      TextColumn("{task.fields[sr]}"), TimeElapsedColumn(),
                                      console=Console(stderr=True), transient=False)
            self._progress.__enter__()
            self._task = self._progress.add_task(self.label, total=self.total, completed=self.done,
                                                 rate="", sr=self._sr())
        return self

    def _sr(self) -> str:
        return f"SR {self.successes / self.done:.1%}" if self.done else "SR -"

    def advance(self, success: bool) -> None:
        self.done += 1
        self.successes += int(success)
        if self._progress is not None:
            elapsed = max(time.perf_counter() - self._started, 1e-9)
            rate = f"{(self.done - self.start_done) / elapsed:.1f} episodes/s"
            self._progress.update(self._task, completed=self.done, rate=rate, sr=self._sr())

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.__exit__(*exc)
        return False


LOADED_RECORD_FIELDS = ("id", "key", "scene", "room", "target", "index", "start", "optimal_length",
                        "max_steps", "seed", "success", "length", "spl", "ended_by", "steps")
"""Fields of an episode record that ``report``, ``compare`` and ``failures`` read."""


def load_run(folder: Path) -> tuple[dict, list[dict]]:
    """(manifest, records) of a finished run folder, checked."""
    folder = Path(folder)
    manifest_path, episodes_path = folder / "manifest.json", folder / "episodes.jsonl"
    if not manifest_path.is_file() or not episodes_path.is_file():
        raise DitaevalError(f"{folder}: not a run folder (needs manifest.json and episodes.jsonl; "
                            f"make one with `ditaeval run`)")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        raise DitaevalError(f"{manifest_path}: not valid JSON; the file is corrupt") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("config", {}), dict):
        raise DitaevalError(f"{manifest_path}: not a ditaeval run manifest; rerun the run "
                            f"into a new --out")
    records = read_jsonl(episodes_path)
    if not records:
        raise DitaevalError(f"{episodes_path}: holds no episodes")
    for number, record in enumerate(records, start=1):
        if not isinstance(record, dict):
            raise DitaevalError(f"{episodes_path}: record {number} is not an episode record; it is "
                                f"not an episodes.jsonl of `ditaeval run`")
        missing = [name for name in LOADED_RECORD_FIELDS if name not in record]
        if missing:
            raise DitaevalError(f"{episodes_path}: episode record {number} lacks {missing[0]!r}; "
                                f"it is not an episodes.jsonl of `ditaeval run`")
    expected = manifest.get("config", {}).get("episodes")
    if expected is not None and len(records) != expected:
        raise DitaevalError(f"{folder}: {len(records)} of {expected} episodes finished; "
                            f"finish it with `ditaeval run ... --resume --out {folder}`")
    return manifest, records
