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
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

import ditaeval
from ditaeval.agents.base import Agent
from ditaeval.agents.plugins import CheckedAgent, PluginError, describe, load_object
from ditaeval.agents.registry import (
    AGENT_NAMES,
    check_frame_features,
    check_shipped_settings,
    make_agent,
    paper_agent,
    resolve_checkpoints,
)
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.processes import AgentRecipe, evaluate_in_processes, processes_for
from ditaeval.evaluate.rollout import episode_uniforms, evaluate_episodes, record_line
from ditaeval.evaluate.run_folder import read_manifest, read_records
from ditaeval.io import (
    RUN,
    append_line,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_output_folder,
    exclusive_folder,
    portable_path,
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
    # A plug-in agent's (docs/PLUGINS.md): --agent-option KEY=VALUE pairs and --device. In the
    # fingerprint only when set, so the runs of shipped agents keep their manifests.
    agent_options: dict[str, str] = field(default_factory=dict)
    device: str = "cpu"


@dataclass
class RunResult:
    """What `run` did: the folder, its summary and title, episodes in all and new this time,
    wall seconds, and whether the folder held this run finished already (nothing was run)."""

    out: Path
    summary: dict
    title: str
    episodes: int
    new_episodes: int
    seconds: float = 0.0
    already_complete: bool = False


def default_run_name(config: RunConfig) -> str:
    agent = re.sub(r"[^\w.+-]+", "-", config.agent)  # a plug-in's module:factory names no folder
    return f"{agent}-{config.split or 'scenes'}-s{config.seed}"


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
    if paper_agent(config.agent) == "dita" or config.agent not in AGENT_NAMES:  # a plug-in gets it too
        parts += ["--threshold", f"{config.threshold:g}"]
    for key, value in config.agent_options.items():
        parts += ["--agent-option", f"{key}={value}"]
    if config.device != "cpu":
        parts += ["--device", config.device]
    if config.scenes:
        parts += ["--scenes", ",".join(config.scenes)]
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


def _settings_fingerprint(config: RunConfig, checkpoints: dict[str, Path], world_info: dict) -> dict:
    """What decides a run's episodes and agent: settings, checkpoint and data hashes."""
    settings = asdict(config)
    for kind in ("policy", "judge", "data_dir"):
        settings.pop(kind)  # paths may move; their content hashes below decide
    for name, unset in (("agent_options", {}), ("device", "cpu")):
        if settings[name] == unset:
            settings.pop(name)
    settings["checkpoint_sha256"] = {kind: sha256_file(path) for kind, path in checkpoints.items()}
    settings["world"] = {k: v for k, v in world_info.items() if k != "path"}
    return settings


def _fingerprint(config: RunConfig, checkpoints: dict[str, Path], world_info: dict,
                 specs: list[EpisodeSpec]) -> dict:
    """The manifest's ``config``: ``_settings_fingerprint`` and the episodes' count and hash."""
    settings = _settings_fingerprint(config, checkpoints, world_info)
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
    if batch_size < 1:
        raise DitaevalError(f"--batch-size must be at least 1 (got {batch_size})")
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise DitaevalError(f"--jobs must be at least 1 (got {jobs})")
    if config.split is not None:
        split_scene_names(config.split)  # an unknown split is an error even beside --scenes
    checkpoints = resolve_checkpoints(config.agent, config.policy and Path(config.policy),
                                      config.judge and Path(config.judge))
    if config.agent in AGENT_NAMES:
        check_shipped_settings(config.agent, config.device, config.agent_options)
    else:  # a plug-in: its module and factory are found before any scene is built
        load_object(config.agent, known=AGENT_NAMES)
    world = World.open(config.data_dir, cache_dir, config.world_seed)
    names = world.scene_names(config.split, config.scenes)
    if len(names) * config.per_scene > MAX_EPISODES:
        raise DitaevalError(f"{len(names)} scenes x {config.per_scene} episodes per scene is more than "
                            f"{MAX_EPISODES} episodes for one run; lower --per-scene or split the "
                            f"scenes over several runs with --scenes")
    build_missing(world, names, progress=progress)  # on every core, before the first load
    world_info = world.describe(names)
    if not resume:
        complete = _complete_run(out, _settings_fingerprint(config, checkpoints, world_info))
        if complete is not None:
            return RunResult(out=out, summary=complete, title=_title(config, complete["episodes"], names, world),
                             episodes=complete["episodes"], new_episodes=0,
                             seconds=time.perf_counter() - started, already_complete=True)
    check_frame_features(config.agent, world, names)
    with _preparing(len(names), enabled=progress) as advance:  # loads (or builds) every scene
        specs = sample_episodes(world, names, config.per_scene, config.seed, on_scene=advance)
    fingerprint = _fingerprint(config, checkpoints, world_info, specs)
    title = _title(config, len(specs), names, world)
    check_output_folder(out, RUN)  # not into a training's or an ablation's folder
    with exclusive_folder(out, "run"):  # one writer: a second run on --out is refused
        existing, finished = _finished_part(out, fingerprint, specs)
        if existing and not resume:
            state = (f"an unfinished run ({len(finished)} of {len(specs)} episodes)" if len(finished) < len(specs)
                     else "a run of every episode but no readable summary.json")
            raise DitaevalError(f"{out} holds {state} with these settings; pass --resume to finish it, "
                                f"or --out for a new folder")
        agent = make_agent(config.agent, min(batch_size, max(1, len(specs) - len(finished))),
                           checkpoints, config.threshold, config.device, config.agent_options)
        _preflight(agent, world, specs)
        log_size = (out / "episodes.jsonl").stat().st_size if existing else 0
        if not existing:
            atomic_write_json(out / "manifest.json", {
                "command": command_line(config, out, batch_size),
                "config": fingerprint,
                "batch_size": batch_size,
                "seeds": {"episodes": config.seed, "world": config.world_seed,
                          "bootstrap": config.bootstrap_seed,
                          "episode_streams": "numpy default_rng(spec.seed).random((max_steps, 3))"},
                "checkpoints": {kind: {"path": portable_path(path), "sha256": fingerprint["checkpoint_sha256"][kind]}
                                for kind, path in checkpoints.items()},
                "world": world_info,
                "scenes": names,
                "versions": _versions(),
                **({"plugin": describe(config.agent)} if isinstance(agent, CheckedAgent) else {}),
            })
            (out / "episodes.jsonl").touch()

        display = _Progress(len(specs), len(finished), sum(bool(r["success"]) for r in finished),
                            config.agent, enabled=progress)
        recipe = AgentRecipe(config.agent, checkpoints, config.threshold,
                             config.data_dir and Path(config.data_dir), world.cache_dir, config.world_seed,
                             config.device, config.agent_options)
        try:
            new_records = _evaluate_into(out / "episodes.jsonl", world, specs[len(finished):], agent, recipe,
                                         batch_size, jobs, display, on_record)
        except PluginError as err:  # a plug-in broke its protocol: keep no record of it
            raise PluginError(f"{err}; {_discard(out, existing, log_size)}") from None
        records = finished + new_records
        summary = _write_summary(out, config, records, names, title)
        return RunResult(out=out, summary=summary, title=title, episodes=len(records),
                         new_episodes=len(new_records), seconds=time.perf_counter() - started)


def _discard(out: Path, existing: list[str], log_size: int) -> str:
    """Undo what this invocation wrote to ``out`` (a fresh run: its files; a resumed one: the
    records appended to its log); returns what the folder holds now, for the error line."""
    log = out / "episodes.jsonl"
    if not existing:
        for name in ("manifest.json", "episodes.jsonl"):
            (out / name).unlink(missing_ok=True)
        return f"nothing of this run was kept in {out}"
    if log.is_file() and log.stat().st_size > log_size:
        atomic_write_bytes(log, log.read_bytes()[:log_size])
    return f"{out} holds what it held before"


def _complete_run(out: Path, settings: dict) -> dict | None:
    """The summary of the run finished in ``out`` with these settings (its episodes follow
    from them), or None: no such run there, and the full check decides.

    A cheap check, so that rerunning a finished run answers at once: the manifest's
    settings, checkpoint and data hashes, and a summary and an episode log of the same
    number of episodes."""
    summary_path, manifest_path, log_path = (out / name for name in ("summary.json", "manifest.json",
                                                                    "episodes.jsonl"))
    if not (summary_path.is_file() and manifest_path.is_file() and log_path.is_file()):
        return None
    old = read_manifest(manifest_path)["config"]
    if _first_difference({key: old.get(key) for key in settings}, settings):
        return None
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    episodes = old.get("episodes")
    if not isinstance(summary, dict) or summary.get("episodes") != episodes:
        return None
    with log_path.open("rb") as log:
        lines = sum(1 for line in log if line.strip())
    return summary if lines == episodes else None


def _finished_part(out: Path, fingerprint: dict, specs: list[EpisodeSpec]) -> tuple[list[str], list[dict]]:
    """(run files already in ``out``, the records finished there). A folder of a run with
    other settings is refused."""
    manifest_path = out / "manifest.json"
    existing = [name for name in RUN_FILES if (out / name).exists()]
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
        if on_record is not None:
            on_record(record)

    def finished(record: dict) -> None:  # the display counts episodes as they end, in any order
        display.advance(record["success"])

    with display:
        try:
            processes = processes_for(len(specs), jobs)
            if processes > 1:
                return evaluate_in_processes(world, agent, recipe, specs, batch_size, processes,
                                             on_record=write, on_finished=finished)
            if specs:
                return evaluate_episodes(world, specs, agent, batch_size, on_record=write, on_finished=finished)
            return []
        finally:  # also on Ctrl-C or an error: every finished episode reaches the file
            log.flush()


def _title(config: RunConfig, episodes: int, names: list[str], world: World) -> str:
    """The run's one-line title (tables.md and the terminal)."""
    where = ", ".join(names) if config.scenes or not config.split else config.split
    return f"{config.agent} on {where} ({episodes} episodes, seed {config.seed}, {world.describe_short()})"


def _write_summary(out: Path, config: RunConfig, records: list[dict], names: list[str], title: str) -> dict:
    """summary.json, tables.md and tables.csv of the finished run; returns the summary."""
    from ditaeval.evaluate.metrics import summarize, tables_csv, tables_markdown  # pandas, scipy

    summary = summarize(records, config.bootstrap_resamples, config.bootstrap_seed)
    summary["run"] = {"agent": config.agent, "split": config.split, "seed": config.seed,
                      "scenes": len(names)}
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "tables.md", tables_markdown([summary], title))
    atomic_write_text(out / "tables.csv", tables_csv([summary]))
    return summary


def _preflight(agent: Agent, world: World, specs: list[EpisodeSpec]) -> None:
    """Start the first episode of every scene once, so an agent that cannot run on some
    scene (e.g. a judge made for other frame features) fails before any file is written.
    A plug-in (``CheckedAgent``) also takes the first step of the first episode, checked
    (``plugins.check_step``); every episode of the run starts with ``reset`` after it."""
    first_of_scene = {}
    for spec in specs:
        first_of_scene.setdefault(spec.scene, spec)
    slot = np.zeros(1, dtype=np.int64)
    for spec in first_of_scene.values():
        agent.reset(slot, [spec], [world.load(spec.scene)])
    if isinstance(agent, CheckedAgent) and specs:
        scene = world.load(specs[0].scene)
        agent.reset(slot, [specs[0]], [scene])
        agent.act(slot, np.array([scene.state_id(specs[0].start)], dtype=np.int64), episode_uniforms(specs[0])[:1])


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

