"""One run's episodes on several processes, handed on as one process would hand them.

``evaluate_in_processes`` deals the episodes round-robin (episode k of the list to share
k mod jobs): this process runs share 0 with the agent it has, and ``jobs - 1`` spawned
processes rebuild the world and the agent from an ``AgentRecipe`` and run the others, each
``evaluate_episodes`` on one torch thread. Records are handed on in the list's order as
soon as they and every earlier one are in, so a run folder's ``episodes.jsonl`` grows as
it does with one process and ``--resume`` works the same. An episode's numbers do not
depend on the batch it runs in (rows padded to ``MIN_INVARIANT_ROWS``, one thread), so the
records are those of one process, byte for byte (tested).

A spawned process pays seconds of imports and checkpoint loading before its first episode
(docs/SCALING.md), so a share below ``MIN_EPISODES_PER_PROCESS`` episodes is not worth one
(``processes_for``).
"""

from __future__ import annotations

import multiprocessing
import queue
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ditaeval.agents.plugins import PluginError
from ditaeval.agents.registry import make_agent
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.rollout import evaluate_episodes
from ditaeval.lifetime import exit_with_parent
from ditaeval.world.episodes import EpisodeSpec
from ditaeval.world.source import World

MIN_EPISODES_PER_PROCESS = 200
_POLL_SECONDS = 1.0  # how often a wait for records checks that the workers are alive


@dataclass(frozen=True)
class AgentRecipe:
    """What a worker process needs to rebuild the run's world and agent (``agent``: a shipped
    name or a plug-in's spec, rebuilt from it with its ``device`` and ``options``)."""

    agent: str
    checkpoints: dict[str, Path]
    threshold: float
    data_dir: Path | None
    cache_dir: Path | None
    world_seed: int
    device: str = "cpu"
    options: dict[str, str] = field(default_factory=dict)


def processes_for(episodes: int, jobs: int) -> int:
    """Processes worth starting for ``episodes`` episodes with ``jobs`` allowed (>= 1)."""
    return max(1, min(jobs, episodes // MIN_EPISODES_PER_PROCESS))


def evaluate_in_processes(world: World, agent, recipe: AgentRecipe, specs: list[EpisodeSpec],
                          batch_size: int, jobs: int,
                          on_record: Callable[[dict], None] | None = None,
                          on_finished: Callable[[dict], None] | None = None) -> list[dict]:
    """``evaluate_episodes(world, specs, agent, batch_size, on_record, on_finished)`` on
    ``jobs`` processes (this one included); same records, same order of ``on_record`` calls
    (``on_finished`` as each record reaches this process)."""
    shares = [specs[k::jobs] for k in range(jobs)]
    context = multiprocessing.get_context("spawn")  # a fork of a process running torch may hang
    records = context.Queue()
    workers = [context.Process(target=_worker, args=(recipe, share, batch_size, records), daemon=True)
               for share in shares[1:] if share]
    merged = _InOrder(specs, on_record, on_finished)
    for worker in workers:
        worker.start()
    try:
        def own(record: dict) -> None:
            merged.add(record)
            _take(records, merged, workers, wait=False)

        evaluate_episodes(world, shares[0], agent, batch_size, on_finished=own)
        while not merged.complete():
            _take(records, merged, workers, wait=True)
    finally:
        for worker in workers:
            if worker.is_alive():
                worker.terminate()
            worker.join()
    return merged.records


class _InOrder:
    """Records by episode, handed to ``on_record`` in the order of ``specs`` (and to
    ``on_finished`` as they come)."""

    def __init__(self, specs: list[EpisodeSpec], on_record: Callable[[dict], None] | None,
                 on_finished: Callable[[dict], None] | None = None):
        self.position = {spec.id: index for index, spec in enumerate(specs)}
        self.slots: list[dict | None] = [None] * len(specs)
        self.next = 0
        self.on_record = on_record
        self.on_finished = on_finished

    def add(self, record: dict) -> None:
        self.slots[self.position[record["id"]]] = record
        if self.on_finished is not None:
            self.on_finished(record)
        while self.next < len(self.slots) and self.slots[self.next] is not None:
            if self.on_record is not None:
                self.on_record(self.slots[self.next])
            self.next += 1

    def complete(self) -> bool:
        return self.next == len(self.slots)

    @property
    def records(self) -> list[dict]:
        return self.slots  # type: ignore[return-value]  # complete: no None left


def _take(records, merged: _InOrder, workers: list, wait: bool) -> None:
    """Move what the workers sent into ``merged`` (``wait``: at least one message, checking
    every ``_POLL_SECONDS`` that no worker died without a word)."""
    while True:
        try:
            message = records.get(timeout=_POLL_SECONDS) if wait else records.get_nowait()
        except queue.Empty:
            if not wait:
                return
            dead = [w for w in workers if w.exitcode not in (None, 0)]
            if dead:
                raise DitaevalError(f"an evaluation process stopped (exit code {dead[0].exitcode}, "
                                    f"e.g. out of memory); rerun with --resume, or --jobs 1") from None
            continue
        if isinstance(message, _Failure):
            raise (PluginError if message.plugin else DitaevalError)(f"an evaluation process failed: "
                                                                     f"{message.error}")
        merged.add(message)
        wait = False  # got one: take the rest without blocking


@dataclass(frozen=True)
class _Failure:
    error: str
    plugin: bool = False  # a plug-in broke its protocol (the runner then keeps no file of the run)


def _worker(recipe: AgentRecipe, specs: list[EpisodeSpec], batch_size: int, records) -> None:
    """A spawned process: rebuild the world and agent, evaluate ``specs``, send each record."""
    exit_with_parent()
    try:
        world = World.open(recipe.data_dir, recipe.cache_dir, recipe.world_seed)
        agent = make_agent(recipe.agent, min(batch_size, len(specs)), recipe.checkpoints, recipe.threshold,
                           recipe.device, recipe.options)
        evaluate_episodes(world, specs, agent, batch_size, on_finished=records.put)  # the driver orders them
    except PluginError as err:
        records.put(_Failure(str(err), plugin=True))
    except Exception as err:  # reported by the driver as one line
        records.put(_Failure(f"{type(err).__name__}: {err}"))
