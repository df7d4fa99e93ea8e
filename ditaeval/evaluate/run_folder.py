"""The one reader of run folders (``runs/<name>/``, docs/ARCHITECTURE.md "Run folder").

``load_run(folder)`` checks the folder once: ``manifest.json`` is an object of the shape
``ditaeval run`` writes, every line of ``episodes.jsonl`` is an episode record with the
documented fields and types, in increasing id order. Anything else is a one-line
``DitaevalError`` naming the file (and line). ``compare``, ``report`` and ``failures``
need a finished run; the viewer passes ``allow_unfinished=True`` to look at a run that is
still going or was interrupted (fewer records than the manifest plans, no summary.json,
a last line cut off by a kill).

``Run.open_world`` opens the data the run was made on and checks that it is the same.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from ditaeval.agents.base import DECISIONS
from ditaeval.errors import DitaevalError
from ditaeval.schema import (
    BOOL,
    COUNT,
    FRACTION,
    INT,
    LIST,
    OBJECT,
    POSITIVE,
    PROBABILITY,
    TEXT,
    Check,
    field_problem,
    is_fraction,
    one_of,
    read_json,
)
from ditaeval.world.scene import NUM_ACTIONS
from ditaeval.world.source import World

RUNS_ROOT = Path("runs")
MANIFEST_FILE = "manifest.json"
EPISODES_FILE = "episodes.jsonl"
REMAKE = "make the run again with `ditaeval run` into a new --out"


# -- episode records -----------------------------------------------------------------------------
RECORD_FIELDS: dict[str, Check] = {
    "id": COUNT, "key": TEXT, "scene": TEXT, "room": TEXT, "target": TEXT, "index": COUNT,
    "start": TEXT, "optimal_length": POSITIVE, "max_steps": POSITIVE, "seed": INT, "agent": TEXT,
    "steps": (LIST[0], "a list of steps"), "final_state": TEXT,
    "success": BOOL, "length": COUNT, "spl": FRACTION, "ended_by": one_of("done", "max_steps"),
}
"""The fields of an episode record (docs/ARCHITECTURE.md) and what each must hold."""

STEP_FIELDS: dict[str, Check] = {
    "t": COUNT, "state": TEXT,
    "action": (lambda v: type(v) is int and 0 <= v < NUM_ACTIONS, f"an action 0..{NUM_ACTIONS - 1}"),
    "p_lambda": PROBABILITY, "p_d": PROBABILITY,
    "decision": (lambda v: type(v) is str and v in DECISIONS, "one of " + ", ".join(DECISIONS)),
    "policy_action": (lambda v: type(v) is int and -1 <= v < NUM_ACTIONS,
                      f"an action 0..{NUM_ACTIONS - 1} or -1 (no policy)"),
    "detected": BOOL, "visible": BOOL,
}


def _steps_problem(steps: list) -> str | None:
    for t, step in enumerate(steps):
        if not isinstance(step, dict):
            return f"step {t} is not an object"
        problem = field_problem(step, STEP_FIELDS)
        if problem is not None:
            return f"step {t} {problem}"
        if step["t"] != t:
            return f"step {t} has 't' {step['t']}"
    return None


def validate_record(record: object, where: str, remedy: str = REMAKE) -> dict:
    """``record`` if it is an episode record of docs/ARCHITECTURE.md, else a one-line
    ``DitaevalError`` starting with ``where`` (e.g. ``"runs/x/episodes.jsonl: line 3"``).

    Checks every documented field, its type and range (numbers finite), each step's
    fields, ``step["t"]`` counting from 0, ``length == len(steps) <= max_steps`` and an
    SPL of 0 for a failure. Extra fields are allowed.
    """
    if not isinstance(record, dict):
        raise DitaevalError(f"{where} is not an episode record (a JSON object); {remedy}")
    problem = field_problem(record, RECORD_FIELDS) or _steps_problem(record["steps"])
    if problem is None and record["length"] != len(record["steps"]):
        problem = f"'length' is {record['length']}, its 'steps' hold {len(record['steps'])}"
    if problem is None and record["length"] > record["max_steps"]:
        problem = f"'length' {record['length']} exceeds its 'max_steps' {record['max_steps']}"
    if problem is None and not record["success"] and record["spl"] != 0:
        problem = f"'spl' is {record['spl']} for a failed episode (must be 0)"
    if problem is not None:
        raise DitaevalError(f"{where}: the episode record {problem}; {remedy}")
    return record


def read_records(path: str | os.PathLike, allow_cut_last_line: bool = False,
                 remedy: str | None = None) -> list[dict]:
    """The checked episode records of an ``episodes.jsonl`` (``validate_record``), in file order.

    Refuses (one line naming the file and line) a file that is not UTF-8, a line that is
    not JSON or not a record, and ids that do not increase. A last line without its
    newline was cut off by a kill: refused, or dropped when ``allow_cut_last_line``.
    Blank lines are skipped. ``remedy`` ends each error (default: make the run again, or
    finish it for a cut line).
    """
    path = Path(path)
    cut_remedy = remedy or (f"the run was interrupted; finish it with `ditaeval run ... --resume "
                            f"--out {path.parent}`")
    remedy = remedy or REMAKE
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise DitaevalError(f"{path}: line {line} is not UTF-8 text (a binary or damaged file); "
                            f"{remedy}") from None
    lines = text.split("\n")
    if lines.pop() and not allow_cut_last_line:  # "" when the file ends with a newline
        raise DitaevalError(f"{path}: line {len(lines) + 1} is cut off (no newline at its end): "
                            f"{cut_remedy}")
    records: list[dict] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path}: line {number}"
        try:
            value = json.loads(line)
        except json.JSONDecodeError as err:
            raise DitaevalError(f"{where} is not valid JSON ({err.msg}); the file is damaged, "
                                f"{remedy}") from None
        record = validate_record(value, where, remedy)
        if records and record["id"] <= records[-1]["id"]:
            raise DitaevalError(f"{where}: episode id {record['id']} follows id {records[-1]['id']}; "
                                f"episode ids must increase (each episode once), {remedy}")
        records.append(record)
    return records


# -- manifest -------------------------------------------------------------------------------------
MANIFEST_FIELDS: dict[str, Check] = {
    "command": TEXT, "config": OBJECT, "checkpoints": OBJECT, "world": OBJECT,
    "scenes": (lambda v: isinstance(v, list) and bool(v) and all(type(s) is str for s in v),
               "a list of scene names"),
}
"""What readers take from ``manifest.json``; the objects in it hold the fields below."""
CONFIG_FIELDS: dict[str, Check] = {"agent": TEXT, "episodes": COUNT, "bootstrap_resamples": POSITIVE,
                                   "bootstrap_seed": INT}
SOURCE_FIELDS: dict[str, dict[str, Check]] = {  # the fields of "world", by its kind
    "builtin": {"hash": TEXT, "world_seed": INT, "generator_version": INT},
    "offline": {"hash": TEXT, "path": TEXT},
}
WORLD_FIELDS: dict[str, Check] = {
    "kind": (lambda v: type(v) is str and v in SOURCE_FIELDS, '"builtin" or "offline"')}
CHECKPOINT_FIELDS: dict[str, Check] = {"path": TEXT, "sha256": TEXT}


def _manifest_problem(manifest: object) -> str | None:
    if not isinstance(manifest, dict):
        return "not a JSON object"
    problem = (field_problem(manifest, MANIFEST_FIELDS)
               or field_problem(manifest["config"], CONFIG_FIELDS, "config.")
               or field_problem(manifest["world"], WORLD_FIELDS, "world."))
    if problem is not None:
        return problem
    world, checkpoints = manifest["world"], manifest["checkpoints"]
    content = world.get("scene_content", {})
    if not isinstance(content, dict) or not all(type(h) is str for h in content.values()):
        return "'world.scene_content' is not an object of scene -> hash"
    problem = (field_problem(world, SOURCE_FIELDS[world["kind"]], "world.")
               or field_problem(checkpoints, dict.fromkeys(checkpoints, OBJECT), "checkpoints."))
    for kind, checkpoint in checkpoints.items():
        problem = problem or field_problem(checkpoint, CHECKPOINT_FIELDS, f"checkpoints.{kind}.")
    return problem


def read_manifest(path: Path) -> dict:
    """The checked ``manifest.json`` of a run (``MANIFEST_FIELDS`` and the objects in it)."""
    try:
        manifest = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise DitaevalError(f"{path}: not valid JSON text; the file is damaged, {REMAKE}") from None
    problem = _manifest_problem(manifest)
    if problem is not None:
        raise DitaevalError(f"{path}: not a ditaeval run manifest ({problem}); {REMAKE}")
    return manifest


# -- runs -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint as the manifest records it: the path given to the run and its sha256."""

    path: str
    sha256: str


@dataclass(frozen=True)
class Run:
    """A checked run folder: its manifest and its episode records (ids increasing)."""

    folder: Path
    manifest: dict
    records: tuple[dict, ...]
    _by_id: dict[int, dict] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_by_id", {record["id"]: record for record in self.records})

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def ids(self) -> list[int]:
        return [record["id"] for record in self.records]

    @property
    def checkpoints(self) -> dict[str, Checkpoint]:
        """The checkpoints the run used, by kind (``policy``, ``judge``)."""
        return {kind: Checkpoint(info["path"], info["sha256"])
                for kind, info in self.manifest["checkpoints"].items()}

    def record(self, episode_id: int) -> dict:
        """The record of one episode (a one-line error names the ids there are)."""
        if episode_id not in self._by_id:
            ids = self.ids
            raise DitaevalError(f"no episode {episode_id} in {self.folder} (it holds {len(ids)} "
                                f"episodes, ids {ids[0]}..{ids[-1]})")
        return self._by_id[episode_id]

    def open_world(self, data_dir: str | os.PathLike | None = None,
                   cache_dir: str | os.PathLike | None = None, check_scenes: bool = True) -> World:
        """The world the run was made on: the manifest's data source, or ``data_dir``.

        Refuses a run of another version of the built-in world and an offline folder that
        is gone. ``data_dir`` (``--data-dir``) replaces the manifest's source, e.g. data
        that moved. With ``check_scenes`` the run's scenes here must hash as those it was
        made on (this loads every scene of the run; ``scenes_match``).
        """
        if data_dir is not None:
            world = World.open(data_dir, cache_dir)
        else:
            world = self._recorded_world(cache_dir)
        if check_scenes and not self.scenes_match(world):
            raise DitaevalError(f"the scenes of {world.describe_short()} differ from those "
                                f"{self.folder} was made on; pass the --data-dir it was made on, "
                                f"or rerun `ditaeval run` on this data")
        return world

    def _recorded_world(self, cache_dir: str | os.PathLike | None) -> World:
        source = self.manifest["world"]
        if source["kind"] == "offline":
            if not Path(source["path"]).is_dir():
                raise DitaevalError(f"the run was made on {source['path']}, which is not there any "
                                    f"more; pass --data-dir")
            return World.open(source["path"], cache_dir)
        from ditaeval.world.builtin import GENERATOR_VERSION

        if source["generator_version"] != GENERATOR_VERSION:
            raise DitaevalError(f"{self.folder} was made on version {source['generator_version']} of "
                                f"the built-in world, this is version {GENERATOR_VERSION}; rerun "
                                f"`ditaeval run` to make it on this version")
        return World.open(None, cache_dir, source["world_seed"])

    @property
    def scene_content(self) -> dict[str, str] | None:
        """Each scene's content hash as the run recorded it (``World.describe``), or None
        for a run made before manifests recorded them."""
        return self.manifest["world"].get("scene_content")

    def scenes_match(self, world: World) -> bool:
        """Whether the run's scenes in ``world`` are those it was made on (loads them all):
        by content where the manifest records it, else by the hash of their source files."""
        described = world.describe(list(self.manifest["scenes"]))
        if self.scene_content is not None:
            return described["scene_content"] == self.scene_content
        return described["hash"] == self.manifest["world"]["hash"]


def world_difference(run_a: Run, run_b: Run, scenes: set[str] | None = None) -> str | None:
    """How the data ``run_a`` and ``run_b`` were made on differ on ``scenes`` (default:
    the scenes both ran), as a phrase, or None when it is the same: the kind of world,
    the built-in world's seed and version, then each scene's content hash (or, for a run
    that did not record them, the hash of the scenes' source files over the same scenes)."""
    world_a, world_b = run_a.manifest["world"], run_b.manifest["world"]
    if world_a["kind"] != world_b["kind"]:
        return f"one was made on {world_a['kind']} data, the other on {world_b['kind']} data"
    if world_a["kind"] == "builtin":
        made = {name: (world_a[name], world_b[name]) for name in ("world_seed", "generator_version")}
        for name, (a, b) in made.items():
            if a != b:
                return f"they were made on built-in worlds of {name.replace('_', ' ')} {a} and {b}"
    if scenes is None:
        scenes = set(run_a.manifest["scenes"]) & set(run_b.manifest["scenes"])
    content_a, content_b = run_a.scene_content, run_b.scene_content
    if content_a is not None and content_b is not None:
        for scene in sorted(scenes):
            if content_a.get(scene) != content_b.get(scene):
                return f"scene {scene} holds other data in one than in the other (its content hash)"
    elif run_a.manifest["scenes"] == run_b.manifest["scenes"] and world_a["hash"] != world_b["hash"]:
        return "their scenes' source files hash differently"
    return None


def load_run(folder: str | os.PathLike, allow_unfinished: bool = False) -> Run:
    """The checked run folder ``folder`` (see the module docstring).

    A finished run has every episode its manifest plans; ``allow_unfinished`` accepts
    fewer (at least one) and drops a last line cut off by a kill.
    """
    folder = Path(folder)
    manifest_path, episodes_path = folder / MANIFEST_FILE, folder / EPISODES_FILE
    if not manifest_path.is_file() or not episodes_path.is_file():
        raise DitaevalError(f"{folder}: not a run folder (needs {MANIFEST_FILE} and {EPISODES_FILE}; "
                            f"make one with `ditaeval run`)")
    manifest = read_manifest(manifest_path)
    records = read_records(episodes_path, allow_cut_last_line=allow_unfinished)
    planned = manifest["config"]["episodes"]
    if len(records) > planned:
        raise DitaevalError(f"{episodes_path}: holds {len(records)} episodes, its manifest plans "
                            f"{planned}; the files are of different runs, {REMAKE}")
    if len(records) < planned and not allow_unfinished:
        raise DitaevalError(f"{folder}: {len(records)} of {planned} episodes finished; "
                            f"finish it with `ditaeval run ... --resume --out {folder}`")
    if not records:
        raise DitaevalError(f"{episodes_path} holds no episode yet; wait for `ditaeval run` to "
                            f"finish one")
    return Run(folder=folder, manifest=manifest, records=tuple(records))


SUMMARY_FILE = "summary.json"
LONG_GROUP = "L>=5"
BOUNDS: Check = (lambda v: isinstance(v, list) and len(v) == 2 and all(b is None or is_fraction(b) for b in v),
                 "two bounds in [0, 1] (or null)")
SUMMARY_GROUP: dict[str, Check] = {"n": COUNT, "successes": COUNT, "sr": PROBABILITY, "spl": PROBABILITY,
                                   "sr_ci": BOUNDS, "spl_ci": BOUNDS}
"""The fields of each group ("all", "L>=5") of ``summary.json`` that readers show."""


def read_summary(run: Run) -> dict:
    """The checked ``summary.json`` of a finished run: the agent and ``SUMMARY_GROUP`` of
    each group, intervals of two bounds, and "all" counting the episodes and successes of
    the run's records (a summary of other episodes is refused)."""
    path = run.folder / SUMMARY_FILE
    remedy = f"rewrite it with `ditaeval run ... --resume --out {run.folder}`"
    if not path.is_file():
        raise DitaevalError(f"{run.folder}: no {SUMMARY_FILE}; {remedy}")
    summary = read_json(path, "a run summary", remedy, {"agent": TEXT, "all": OBJECT, LONG_GROUP: OBJECT})
    problem = (field_problem(summary["all"], SUMMARY_GROUP, "all.")
               or field_problem(summary[LONG_GROUP], SUMMARY_GROUP, f"{LONG_GROUP}."))
    if problem is not None:
        raise DitaevalError(f"{path}: not a run summary (it {problem}); {remedy}")
    counted = (len(run.records), sum(record["success"] for record in run.records))
    if (summary["all"]["n"], summary["all"]["successes"]) != counted:
        raise DitaevalError(f"{path}: counts {summary['all']['n']} episodes and {summary['all']['successes']} "
                            f"successes, episodes.jsonl {counted[0]} and {counted[1]}; {remedy}")
    return summary


def latest_run(runs_root: str | os.PathLike = RUNS_ROOT) -> Path:
    """The run folder under ``runs_root`` whose episodes.jsonl was written last."""
    root = Path(runs_root)
    candidates = [p for p in root.iterdir() if (p / EPISODES_FILE).is_file()] if root.is_dir() else []
    if not candidates:
        raise DitaevalError(f"no run found under {root}/; make one with `ditaeval run` or pass --run DIR")
    return max(candidates, key=lambda p: ((p / EPISODES_FILE).stat().st_mtime_ns, p.name))
