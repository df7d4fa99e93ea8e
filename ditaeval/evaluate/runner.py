"""Seeded, resumable evaluation runs: a configuration in, a run folder out.

``run`` wraps ``rollout.evaluate_episodes`` (batched; records do not depend on the batch
size) with the run folder of docs/ARCHITECTURE.md: ``manifest.json`` first,
``episodes.jsonl`` appended per finished episode, then ``summary.json``, ``tables.md``
and ``tables.csv``. ``--resume`` verifies the manifest, skips finished episodes and
continues, so the final files equal those of an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import json
import platform
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

import ditaeval
from ditaeval.agents.base import Agent
from ditaeval.agents.shipped import AGENT_NAMES, check_frame_features, make_agent, resolve_checkpoints
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.processes import AgentRecipe, evaluate_in_processes, processes_for
from ditaeval.evaluate.rollout import evaluate_episodes, record_line
from ditaeval.evaluate.run_folder import read_manifest, read_records
from ditaeval.io import (
    append_line,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    exclusive_folder,
    sha256_bytes,
    sha256_file,
)
from ditaeval.world.build import build_missing, default_jobs
from ditaeval.world.classes import split_scene_names
from ditaeval.world.episodes import DEFAULT_PER_SCENE, EpisodeSpec, sample_episodes
from ditaeval.world.source import World

RUN_FILES = ("episodes.jsonl", "summary.json", "tables.md", "tables.csv", "manifest.json")
MAX_EPISODES = 100_000
"""Episodes per run: the records are held in memory for the summary (about 25 kB each)."""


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
    """Finished records of an interrupted run (checked by the run-folder reader); drops a
    cut last line from the file too."""
    if not path.is_file():
        return []
    records = read_records(path, allow_cut_last_line=True)
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):  # an append cut short: keep the complete lines only
        atomic_write_bytes(path, data[: data.rfind(b"\n") + 1])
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
        on_record: Callable[[dict], None] | None = None, jobs: int | None = None) -> RunResult:
    """Evaluate ``config`` into the run folder ``out`` (default ``runs/<agent>-<split>-s<seed>``).

    ``on_record`` is called after each record is appended (tests use it to interrupt).
    ``jobs``: processes for the episodes (default: one per CPU, as many as are worth
    starting, ``processes.processes_for``); the records do not depend on it.
    """
    started = time.perf_counter()
    out = Path(out) if out is not None else Path("runs") / default_run_name(config)
    if config.agent not in AGENT_NAMES:
        raise DitaevalError(f"unknown agent {config.agent!r}: use one of {', '.join(AGENT_NAMES)}")
    if batch_size < 1:
        raise DitaevalError(f"--batch-size must be at least 1 (got {batch_size})")
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise DitaevalError(f"--jobs must be at least 1 (got {jobs})")
    if config.split is not None:
        split_scene_names(config.split)  # an unknown split is an error even beside --scenes
    checkpoints = resolve_checkpoints(config.agent, config.policy and Path(config.policy),
                                      config.judge and Path(config.judge))
    world = World.open(config.data_dir, cache_dir, config.world_seed)
    names = world.scene_names(config.split, config.scenes)
    if len(names) * config.per_scene > MAX_EPISODES:
        raise DitaevalError(f"{len(names)} scenes x {config.per_scene} episodes per scene is more than "
                            f"{MAX_EPISODES} episodes for one run; lower --per-scene or split the "
                            f"scenes over several runs with --scenes")
    build_missing(world, names, progress=progress)  # on every core, before the first load
    check_frame_features(config.agent, world, names)
    with _preparing(len(names), enabled=progress) as advance:  # loads (or builds) every scene
        specs = sample_episodes(world, names, config.per_scene, config.seed, on_scene=advance)
    world_info = world.describe(names)
    fingerprint = _fingerprint(config, checkpoints, world_info, specs)
    with exclusive_folder(out, "run"):  # one writer: a second run on --out is refused
        existing, finished = _finished_part(out, resume, fingerprint, specs)
        agent = make_agent(config.agent, min(batch_size, max(1, len(specs) - len(finished))),
                           checkpoints, config.threshold)
        _preflight(agent, world, specs)
        if not existing:
            atomic_write_json(out / "manifest.json", {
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
            (out / "episodes.jsonl").touch()

        display = _Progress(len(specs), len(finished), sum(bool(r["success"]) for r in finished),
                            config.agent, enabled=progress)
        recipe = AgentRecipe(config.agent, checkpoints, config.threshold,
                             config.data_dir and Path(config.data_dir), world.cache_dir, config.world_seed)
        new_records = _evaluate_into(out / "episodes.jsonl", world, specs[len(finished):], agent, recipe,
                                     batch_size, jobs, display, on_record)
        records = finished + new_records
        summary = _write_summary(out, config, records, names, world)
        return RunResult(out=out, summary=summary, episodes=len(records), new_episodes=len(new_records),
                         seconds=time.perf_counter() - started)


def _finished_part(out: Path, resume: bool, fingerprint: dict,
                   specs: list[EpisodeSpec]) -> tuple[list[str], list[dict]]:
    """(run files already in ``out``, the records finished there). A folder of another run,
    or one without ``--resume``, is refused."""
    manifest_path = out / "manifest.json"
    existing = [name for name in RUN_FILES if (out / name).exists()]
    if existing and not resume:
        raise DitaevalError(f"{out} already holds a run ({existing[0]}); pass --resume to finish "
                            f"or check it, or --out for a new folder")
    if not existing:
        return existing, []
    if not manifest_path.is_file():
        raise DitaevalError(f"{out}: has {existing[0]} but no manifest.json; cannot resume "
                            f"it, use a new --out")
    old = read_manifest(manifest_path)["config"]
    difference = _first_difference(old, fingerprint)
    if difference:
        raise DitaevalError(f"{out} holds a run with other settings ({difference}); "
                            f"use another --out, or the same options to resume")
    return existing, _read_finished(out / "episodes.jsonl", specs)


def _evaluate_into(episodes_path: Path, world: World, specs: list[EpisodeSpec], agent: Agent,
                   recipe: AgentRecipe, batch_size: int, jobs: int, display: _Progress,
                   on_record: Callable[[dict], None] | None) -> list[dict]:
    """Evaluate ``specs`` (on up to ``jobs`` processes: ``agent`` here, rebuilt from
    ``recipe`` in the others), appending each record to ``episodes_path`` in order."""
    log = _EpisodeLog(episodes_path)

    def write(record: dict) -> None:
        log.add(record)
        display.advance(record["success"])
        if on_record is not None:
            on_record(record)

    with display:
        try:
            processes = processes_for(len(specs), jobs)
            if processes > 1:
                return evaluate_in_processes(world, agent, recipe, specs, batch_size, processes, on_record=write)
            if specs:
                return evaluate_episodes(world, specs, agent, batch_size, on_record=write)
            return []
        finally:  # also on Ctrl-C or an error: every finished episode reaches the file
            log.flush()


def _write_summary(out: Path, config: RunConfig, records: list[dict], names: list[str],
                   world: World) -> dict:
    """summary.json, tables.md and tables.csv of the finished run; returns the summary."""
    from ditaeval.evaluate.metrics import summarize, tables_csv, tables_markdown  # pandas, scipy

    summary = summarize(records, config.bootstrap_resamples, config.bootstrap_seed)
    summary["run"] = {"agent": config.agent, "split": config.split, "seed": config.seed,
                      "scenes": len(names)}
    atomic_write_json(out / "summary.json", summary)
    where = ", ".join(names) if config.scenes or not config.split else config.split
    title = (f"{config.agent} on {where} ({len(records)} episodes, "
             f"seed {config.seed}, {world.describe_short()})")
    atomic_write_text(out / "tables.md", tables_markdown([summary], title))
    atomic_write_text(out / "tables.csv", tables_csv([summary]))
    return summary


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


@contextlib.contextmanager
def _preparing(scenes: int, enabled: bool) -> Iterator[Callable[[str], None]]:
    """A transient progress bar over the scenes whose episodes are sampled (on stderr)."""
    if not enabled:
        yield lambda name: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("preparing episodes"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[scene]}"), TimeElapsedColumn(),
                  console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task("prepare", total=scenes, scene="")
        yield lambda name: bar.update(task, advance=1, scene=name)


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

