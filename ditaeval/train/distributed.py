"""Training on several processes with torch.distributed: data-parallel, as habitat-baselines'
DD-PPO, with the single process's result (to float rounding; tests/test_train_distributed.py).

N processes (ranks) train one policy. The B training episodes (the env columns) are split
in contiguous blocks: rank r steps columns [r B/N, (r+1) B/N). What keeps every update the
single process's:

- the draws: every rank keeps the single process's generator and draws all it draws, in
  its order: a step's B action uniforms (a rank samples its block's), the scene, target
  and start of every episode that starts on any rank (the done flags are gathered every
  step; a rank starts its own rows), and PPO's permutation of the B columns.
- the gradient: a minibatch of columns (the same on every rank) is split by owner. A
  rank's loss is the mean over its own samples, so its gradient times its share of the
  minibatch's columns, summed over the ranks (one all-reduce), is the gradient of the
  minibatch's mean; clipping and Adam then see that gradient on every rank, so the
  weights stay equal without being broadcast. PPO normalises advantages with the
  minibatch's mean and std over every rank.
- the judge: its buffer receives every rank's effective Done samples in the single
  process's order (step, then column), and every rank runs the same judge updates on the
  same batches (a small MLP on 64 samples: cheaper than an all-reduce would be to set up).
- the counters and log lines are global; rank 0 alone validates and writes files, and its
  resume state is the single process's (gathered), so a run resumes on any process count.

Launch with ``torchrun --nproc_per_node N -m ditaeval train ...`` (torchrun sets RANK,
WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; one process per GPU with --device
cuda) or ``ditaeval train --nproc N`` (N local processes). gloo on the CPU, nccl on CUDA.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch
import torch.distributed as dist

from ditaeval.errors import DitaevalError
from ditaeval.lifetime import exit_with_parent
from ditaeval.train.state import Counters, Learner
from ditaeval.train.stopping import Stopped, StopSignals
from ditaeval.train.training_episodes import TrainingEpisodes

T = TypeVar("T")


def launched_rank() -> int:
    """This process's rank as the launcher set it (0 when nothing launched it)."""
    return int(os.environ.get("RANK", "0"))


def launched_size() -> int:
    """The number of training processes the launcher started (1 when nothing launched it)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


@dataclasses.dataclass(frozen=True)
class Workers:
    """This process's place among the training processes, and their collectives.

    With one process every method is the single-process computation itself.
    """

    num_envs: int  # B, over every process
    rank: int = 0
    size: int = 1
    device: torch.device = torch.device("cpu")  # where the collectives' tensors live

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that validates and writes."""
        return self.rank == 0

    @property
    def first(self) -> int:
        """The first env column of this process's block."""
        return self.rank * (self.num_envs // self.size)

    @property
    def width(self) -> int:
        """How many env columns this process steps."""
        return self.num_envs // self.size

    # -- the setup ----------------------------------------------------------------------------
    def main_first(self, run: Callable[[], T], everyone: bool = True) -> T:
        """``run()`` on rank 0, then (``everyone``) on the other ranks: what rank 0 makes (the
        folder's lock, the built scenes) is there when they start. Rank 0's
        ``DitaevalError`` is raised on every rank (they would otherwise wait for it forever)."""
        if self.size == 1:
            return run()
        message, result = [None], None
        if self.is_main:
            try:
                result = run()
            except DitaevalError as err:
                message = [str(err)]
        dist.broadcast_object_list(message, src=0)
        if message[0] is not None:
            raise DitaevalError(message[0])
        return result if self.is_main or not everyone else run()

    def take_block(self, learner: Learner) -> Learner:
        """``learner`` cut to this process's columns (episodes, memory, previous action
        distributions); the networks, optimizers, buffer and generator stay whole."""
        if self.size == 1:
            return learner
        end = self.first + self.width
        forward = learner.forward.block(self.first, end)  # SAVN: every column's own adaptation
        return dataclasses.replace(learner, episodes=BlockEpisodes(learner.episodes, self), forward=forward,
                                   hidden=tuple(t[self.first:end].clone() for t in learner.hidden),
                                   prev_probs=learner.prev_probs[self.first:end].clone())

    def gathered_learner(self, learner: Learner) -> Learner:
        """``learner`` with every process's columns, as one process holds them (for the
        resume state); every rank must call it."""
        if self.size == 1:
            return learner
        episodes, forward = learner.episodes, learner.forward
        # SAVN's forward keeps every column's own adaptation: gathered too.
        parts = self._gather_objects((episodes.state_dict(), learner.hidden[0].cpu(), learner.hidden[1].cpu(),
                                      learner.prev_probs.cpu(), forward.cpu_state()))
        whole_episodes = TrainingEpisodes(episodes.env.scenes, episodes.parents, self.num_envs, episodes.rules)
        whole_episodes.load_state_dict({name: torch.cat([part[0][name] for part in parts])
                                    for name in parts[0][0]})
        device = learner.prev_probs.device
        h, c, prev_probs = (torch.cat([part[i] for part in parts]).to(device) for i in (1, 2, 3))
        forward = forward.joined([part[4] for part in parts])
        return dataclasses.replace(learner, episodes=whole_episodes, forward=forward, hidden=(h, c),
                                   prev_probs=prev_probs)

    # -- the rollout --------------------------------------------------------------------------
    def every_rank_rows(self, rows: np.ndarray) -> np.ndarray:
        """The global columns (ascending) of every rank's ``rows`` (this rank's local rows)."""
        mine = torch.zeros(self.width, dtype=torch.uint8)
        mine[torch.from_numpy(np.asarray(rows, dtype=np.int64))] = 1
        parts = [torch.empty(self.width, dtype=torch.uint8, device=self.device) for _ in range(self.size)]
        dist.all_gather(parts, mine.to(self.device))
        return np.flatnonzero(torch.cat(parts).cpu().numpy())

    def gathered_rollout(self, rollout, counters: Counters):
        """The rollout with every rank's finished episodes and judge samples, in the single
        process's order, and ``counters`` made global; the steps stay this rank's."""
        if self.size == 1:
            return rollout
        steps = len(rollout.dones)
        local_finished = int(np.stack(rollout.dones).sum())
        local_judge = sum(len(labels) for _, labels, _, _ in rollout.judge_samples)
        parts = self._gather_objects({
            "dones": np.stack(rollout.dones), "returns": rollout.finished_returns,
            "success": rollout.finished_success, "lengths": rollout.finished_lengths,
            "judge": {step: (inputs, labels) for inputs, labels, _, step in rollout.judge_samples}})
        episodes_before = counters.episodes - local_finished
        finished_per_step = np.concatenate([part["dones"] for part in parts], axis=1).sum(axis=1)
        counters.episodes = episodes_before + int(finished_per_step.sum())
        counters.env_steps += steps * (self.num_envs - self.width)
        counters.judge_samples += sum(len(labels) for part in parts for _, labels in part["judge"].values()) \
            - local_judge
        merged = {name: _by_step([part[name] for part in parts], [part["dones"].sum(axis=1) for part in parts])
                  for name in ("returns", "success", "lengths")}
        episodes_at = episodes_before + np.concatenate([[0], np.cumsum(finished_per_step)[:-1]])
        judge_samples = []
        for step in range(steps):
            found = [part["judge"][step] for part in parts if step in part["judge"]]
            if found:
                judge_samples.append((np.concatenate([inputs for inputs, _ in found]),
                                      np.concatenate([labels for _, labels in found]),
                                      int(episodes_at[step]), step))
        return dataclasses.replace(rollout, finished_returns=merged["returns"],
                                   finished_success=merged["success"], finished_lengths=merged["lengths"],
                                   judge_samples=judge_samples)

    # -- the update ---------------------------------------------------------------------------
    def local_columns(self, columns: np.ndarray) -> np.ndarray:
        """The local indices of the global ``columns`` this process steps, in their order."""
        if self.size == 1:
            return columns
        mine = (columns >= self.first) & (columns < self.first + self.width)
        return columns[mine] - self.first

    def summed(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` summed over every rank (a copy; as it is in one process)."""
        if self.size == 1:
            return values
        total = values.clone()
        dist.all_reduce(total)
        return total

    def barrier(self) -> None:
        """Wait until every rank is here (e.g. rank 0's save before they all stop)."""
        if self.size > 1:
            dist.barrier()

    def agreed(self, *flags: bool) -> tuple[bool, ...]:
        """Each flag true where it is true on any rank: a decision every rank then acts on
        alike (a save's collective gather, a stop), whatever rank's clock or signal made it."""
        if self.size == 1:
            return flags
        values = torch.tensor([float(flag) for flag in flags], device=self.device)
        dist.all_reduce(values, op=dist.ReduceOp.MAX)
        return tuple(bool(value) for value in values.tolist())

    def normalised(self, advantages: torch.Tensor) -> torch.Tensor:
        """Advantages minus the minibatch's mean, over its std (every rank's part of it)."""
        if self.size == 1:
            return (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        stats = torch.stack([advantages.sum(), torch.tensor(float(advantages.numel()), device=advantages.device)])
        dist.all_reduce(stats)
        mean = stats[0] / stats[1]
        square = ((advantages - mean) ** 2).sum()
        dist.all_reduce(square)
        return (advantages - mean) / (torch.sqrt(square / (stats[1] - 1)) + 1e-8)

    def summed_gradients(self, parameters: Sequence[torch.nn.Parameter], losses: dict[str, torch.Tensor] | None,
                         share: float, names: Sequence[str]) -> dict[str, torch.Tensor]:
        """Every rank's gradients and losses weighted by its ``share`` of the minibatch and
        summed (one all-reduce): the minibatch's gradient and mean losses, on every rank.

        ``losses`` is None on a rank with no column in the minibatch (it adds zeros); a
        weight without a gradient on every rank keeps none, as in one process.
        """
        if self.size == 1:
            return losses
        flat = [p.grad.reshape(-1) * share if p.grad is not None else torch.zeros(p.numel(), device=p.device)
                for p in parameters]
        has_grad = torch.tensor([float(p.grad is not None) for p in parameters], device=self.device)
        values = torch.stack([losses[name].detach().float() * share if losses else torch.zeros((), device=self.device)
                              for name in names])
        buffer = torch.cat(flat + [has_grad, values])
        dist.all_reduce(buffer)
        sizes = [p.numel() for p in parameters]
        present = buffer[sum(sizes):sum(sizes) + len(parameters)].tolist()
        for parameter, grad, any_grad in zip(parameters, torch.split(buffer[:sum(sizes)], sizes), present,
                                             strict=True):
            parameter.grad = grad.view_as(parameter).clone() if any_grad else None
        return dict(zip(names, buffer[-len(names):], strict=True))

    def _gather_objects(self, value) -> list:
        parts = [None] * self.size
        dist.all_gather_object(parts, value)
        return parts


class BlockEpisodes(TrainingEpisodes):
    """One process's block of the training episodes; new episodes are drawn as one process
    draws them (every rank's, in column order), and this block's are started."""

    def __init__(self, whole: TrainingEpisodes, workers: Workers):
        super().__init__(whole.env.scenes, whole.parents, workers.width, whole.rules)
        end = workers.first + workers.width
        self.load_state_dict({name: value[workers.first:end] for name, value in whole.state_dict().items()})
        self.workers = workers

    def action_uniforms(self, rng: np.random.Generator) -> np.ndarray:
        return rng.random(self.workers.num_envs)[self.workers.first:self.workers.first + self.workers.width]

    def start(self, rows: np.ndarray, rng: np.random.Generator) -> None:
        """Every rank calls it at every step (with no rows where none finished)."""
        first, width = self.workers.first, self.workers.width
        for row in self.workers.every_rank_rows(rows).tolist():
            drawn = self.draw_episode(rng)
            if first <= row < first + width:
                self.begin(row - first, *drawn)


def _by_step(lists: list[list], counts: list[np.ndarray]) -> list:
    """Per-rank lists of per-step entries (``counts[r][t]`` of rank r at step t) merged in
    step order, ranks in order within a step (the single process's column order)."""
    merged, taken = [], [0] * len(lists)
    for step in range(len(counts[0])):
        for rank, entries in enumerate(lists):
            count = int(counts[rank][step])
            merged.extend(entries[taken[rank]:taken[rank] + count])
            taken[rank] += count
    return merged


@contextlib.contextmanager
def joined(device: str, num_envs: int) -> Iterator[Workers]:
    """This process's ``Workers``: one process, or a rank of the process group the launcher
    (torchrun, ``--nproc``) set up; the group is left at the end."""
    size = launched_size()
    if size == 1:
        yield Workers(num_envs)
        return
    if num_envs % size:
        divisors = ", ".join(str(n) for n in range(1, num_envs + 1) if num_envs % n == 0)
        raise DitaevalError(f"{num_envs} training episodes do not split evenly over {size} processes: "
                            f"use a process count that divides them ({divisors})")
    rank, local_rank = launched_rank(), int(os.environ.get("LOCAL_RANK", launched_rank()))
    if device == "cuda":
        if not torch.cuda.is_available():
            raise DitaevalError("--device cuda: no CUDA device is available; use --device cpu")
        if local_rank >= torch.cuda.device_count():
            raise DitaevalError(f"--device cuda: process {local_rank} of this machine has no GPU of its "
                                f"own ({torch.cuda.device_count()} GPUs): start at most one process per GPU")
        torch.cuda.set_device(local_rank)
        backend, where = "nccl", torch.device("cuda", local_rank)
    else:
        backend, where = "gloo", torch.device("cpu")
    dist.init_process_group(backend, rank=rank, world_size=size)
    try:
        yield Workers(num_envs, rank, size, where)
    finally:
        dist.destroy_process_group()


STOP_GRACE_SECONDS = 10
STOPPED_FILE = "stopped.txt"  # rank 0's Stopped: where it stopped, then its signal's name


def run_processes(processes: int, run: Callable, argument, device: str) -> None:
    """``run(argument)`` in ``processes`` local processes joined as one training
    (``ditaeval train --nproc``); a ``DitaevalError`` of theirs is raised here, once.

    On the CPU the processes are forked: they start at once with this process's imports
    (spawned ones import torch again, seconds each); for CUDA they are spawned, as a
    CUDA context cannot be forked.

    The ranks run in their own process group, so a Ctrl-C or SIGTERM reaches them once:
    this process hands each one on to them. On the first they stop together after their
    update with the state saved, and rank 0's ``Stopped`` is raised here; on a second they
    stop at once, and so does this process once they have ended.
    """
    import torch.multiprocessing as mp
    from torch.multiprocessing.spawn import ProcessException

    with tempfile.TemporaryDirectory(prefix="ditaeval-train-") as errors:
        started = mp.start_processes(_started, args=(processes, _free_port(), errors, run, argument),
                                     nprocs=processes, join=False,
                                     start_method="spawn" if device == "cuda" else "fork")

        def hand_on(number: int) -> None:
            for process in started.processes:
                if process.exitcode is None:  # still running (an ended rank's pid may be reused)
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(process.pid, number)

        try:
            # When one stops, the others get time to stop by themselves (an error is met by
            # every rank at the same point) before they are terminated.
            with StopSignals(forward=hand_on, quiet=True):  # rank 0 prints the notice
                while not started.join(grace_period=STOP_GRACE_SECONDS):
                    pass
        except KeyboardInterrupt:  # the second signal: the ranks got it too and stop at once
            for process in started.processes:
                process.join(STOP_GRACE_SECONDS)
                if process.exitcode is None:  # held in a collective's C code, where no handler runs
                    process.kill()
                    process.join()
            raise
        except ProcessException:
            reported = sorted(Path(errors).glob("rank-*.txt"))  # the lowest rank's, when several
            if reported:
                raise DitaevalError(reported[0].read_text(encoding="utf-8")) from None
            stopped = Path(errors, STOPPED_FILE)
            if stopped.is_file():
                where, signal_name = stopped.read_text(encoding="utf-8").split("\n", 1)
                raise Stopped(where, signal_name or None) from None
            raise


def _started(rank: int, processes: int, port: int, errors: str, run: Callable, argument) -> None:
    exit_with_parent()  # a killed `ditaeval train --nproc N` takes its ranks with it
    os.setpgrp()  # signals reach the ranks through run_processes only: once each
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(processes),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    try:
        run(argument)
    except DitaevalError as err:
        Path(errors, f"rank-{rank:05d}.txt").write_text(str(err), encoding="utf-8")
        sys.exit(1)
    except Stopped as err:  # rank 0's says where the training stopped; the parent reports it
        if rank == 0:
            Path(errors, STOPPED_FILE).write_text(f"{err.where}\n{err.signal_name or ''}", encoding="utf-8")
        sys.exit(err.exit_code)
    except KeyboardInterrupt:  # the parent reports the interruption
        sys.exit(130)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]
