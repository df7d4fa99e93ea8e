"""SAVN in the trainer: episodes that adapt while they run, and the meta-gradient.

Every training episode (env column) carries its own adaptation (``savn.SavnEpisodes``:
changes to the shared weights, low-rank for the LSTM) and adapts as in evaluation: after
every 6 steps of an episode that goes on, at most 4 times, one inner SGD step on the
learned loss over those 6 steps, run again with gradients from the memory before them.

The replay of a rollout (PPO's epochs) runs the episodes again on the current shared
weights plus their adaptations, redoing each inner step inside the rollout with
``create_graph``: the actor-critic loss of the steps after it reaches the shared weights
and the learned loss's own weights through it (the original's meta-learning, Wortsman et
al. 2019). An inner step whose 6 steps began in the previous rollout is taken as it was
made during collection (a constant): the meta-gradient is truncated at the rollout's
start, as the LSTM's memory is. Rows' adaptations from before the rollout are constants
too, added to the current shared weights.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch

from ditaeval.agents.baselines.agent import BaselineInputs
from ditaeval.agents.baselines.savn import Savn, SavnEpisodes, SavnRows
from ditaeval.errors import DitaevalError
from ditaeval.world.vector_env import group_rows


class SavnForward:
    """Collection steps (``step`` then ``end_step``) and the replay of SAVN for B columns."""

    def __init__(self, model: Savn, inputs: BaselineInputs, device: torch.device, num_envs: int):
        self.policy = model
        self.inputs = inputs
        self.device = device
        self.gcn_dtype = torch.float32  # no graph network
        self.rows = SavnRows(model)
        self.num_envs = num_envs
        self.episodes = self.rows.start(num_envs)
        self.window: deque = deque(maxlen=model.config.adapt_every)  # last steps' (frame, target, probs) [B]
        self.window_memory = tuple(t.to(device) for t in model.initial_state(num_envs))
        self.window_start = np.zeros(num_envs, dtype=np.int64)  # the rollout step each column's window began
        self._last: tuple | None = None
        self._begin_rollout()

    # -- collection ----------------------------------------------------------------------------
    def _begin_rollout(self) -> None:
        self.start_episodes = self.episodes.detached()
        self.rollout_step = 0
        self.window_start.fill(-1)  # every open window began before this rollout
        self.due: list[np.ndarray] = []
        self.straddling: dict[int, tuple[np.ndarray, SavnEpisodes]] = {}

    def new_weights(self) -> None:
        """A rollout starts: its replay starts from the adaptations as they are now."""
        self._begin_rollout()

    def _rows(self, groups, states: np.ndarray, targets: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        frame, target = self.inputs.rows(groups, states, targets)
        return frame.to(self.device), target.to(self.device)

    @torch.no_grad()
    def step(self, groups, states, targets, detection, context, prev_probs, hidden):
        """logits [B, 6], value [B, 1], (h, c) of all B columns (no gradients)."""
        if len(states) != self.num_envs:
            raise DitaevalError("SAVN steps every training column together (bootstrap_truncated is not "
                                "supported for savn)")
        frame, target = self._rows(groups, states, targets)
        logits, value, (h, c) = self.rows.step(self.rows.weights(self.episodes), self.episodes.up,
                                                     self.episodes.down, frame, target, prev_probs, hidden)
        self._last = (frame, target, prev_probs, (h, c))
        return logits, value, (h, c)

    def end_step(self, done: np.ndarray) -> None:
        """After the environment's step: the inner step of the columns whose episode goes on
        and reached it, the restart of the finished ones. ``done``: bool [B]."""
        frame, target, probs, (h, c) = self._last
        self.window.append((frame, target, probs))
        episodes = self.episodes
        episodes.steps += 1
        due = self._due(episodes, done)
        self.due.append(due)
        if due.any():
            index = torch.from_numpy(np.flatnonzero(due)).to(self.device)
            window = [tuple(part[index] for part in step) for step in self.window]
            memory = tuple(part[index] for part in self.window_memory)
            adapted = self.rows.adapted(episodes.rows(index), window, memory, create_graph=False)
            self.episodes = _scatter(episodes, index, adapted)
            began_before = self.window_start[due] < 0
            if began_before.any():  # the replay takes these inner steps as they are
                columns = np.flatnonzero(due)[began_before]
                self.straddling[self.rollout_step] = (columns, adapted.rows(
                    torch.from_numpy(np.flatnonzero(began_before)).to(self.device)).detached())
            self.window_memory = _where_rows(due, (h, c), self.window_memory, self.device)
        ended = torch.from_numpy(done).to(self.device)
        if done.any():
            self.episodes = self.rows.restarted(self.episodes, ended)
            zeros = tuple(torch.zeros_like(part) for part in self.window_memory)
            self.window_memory = _where_rows(done, zeros, self.window_memory, self.device)
        self.window_start[due | done] = self.rollout_step + 1
        self.rollout_step += 1

    def _due(self, episodes: SavnEpisodes, done: np.ndarray) -> np.ndarray:
        cfg = self.policy.config
        due = (episodes.steps % cfg.adapt_every == 0) & (episodes.adaptations < cfg.max_adaptations)
        return due.cpu().numpy() & ~done

    # -- the replay ----------------------------------------------------------------------------
    def replay(self, rollout, columns: np.ndarray, scenes) -> tuple[torch.Tensor, torch.Tensor]:
        """logits [T, b, 6] and values [T, b] of the rollout's columns (int [b]) with
        gradients, the episodes adapting as they did (inner steps redone, differentiable)."""
        steps, width = len(rollout.actions), len(columns)
        index = torch.from_numpy(columns).to(self.device)
        position = {int(column): row for row, column in enumerate(columns)}
        episodes = self.start_episodes.rows(index)
        hidden = (rollout.h0[index], rollout.c0[index])
        window_memory = hidden
        window: deque = deque(maxlen=self.policy.config.adapt_every)
        window_start = np.full(width, -1, dtype=np.int64)
        logits_out, values_out = [], []
        lstm = self.rows.lstm_matrices()
        for t in range(steps):
            scene_index = rollout.scene_index[t][columns]
            groups = [(scenes[key], rows) for key, rows in group_rows(scene_index)]
            frame, target = self._rows(groups, rollout.states[t][columns], rollout.targets[t][columns])
            probs = rollout.prev_probs[t][index]
            logits, value, hidden = self.rows.step(self.rows.weights(episodes), episodes.up, episodes.down,
                                                   frame, target, probs, hidden, lstm)
            logits_out.append(logits)
            values_out.append(value[:, 0])
            window.append((frame, target, probs))
            episodes = SavnEpisodes(episodes.small, episodes.up, episodes.down, episodes.steps + 1,
                                    episodes.adaptations)
            due = self.due[t][columns]
            done = rollout.dones[t][columns]
            if due.any():
                episodes = self._replay_inner_steps(t, episodes, due, list(window), window_memory, window_start,
                                                    position)
                window_memory = _where_rows(due, hidden, window_memory, self.device)
            if done.any():
                episodes = self.rows.restarted(episodes, torch.from_numpy(done).to(self.device))
                keep = torch.from_numpy(~done).to(self.device, torch.float32)[:, None]
                hidden = (hidden[0] * keep, hidden[1] * keep)
                window_memory = _where_rows(done, hidden, window_memory, self.device)
            window_start[due | done] = t + 1
        return torch.stack(logits_out), torch.stack(values_out)

    def _replay_inner_steps(self, t: int, episodes: SavnEpisodes, due: np.ndarray, window: list[tuple],
                            window_memory, window_start: np.ndarray, position: dict[int, int]) -> SavnEpisodes:
        """The replay's episodes after the inner steps of rollout step t: redone with
        ``create_graph`` where the 6 steps lie in the rollout, as collected otherwise.

        The due rows' 6 steps run again (``SavnRows.adapted``) rather than differentiating
        the replay's own: in a batch the replay's steps also hold the other rows' earlier
        inner steps, through which every later inner step's gradient would pass again."""
        inside = due & (window_start >= 0)
        if inside.any():
            index = torch.from_numpy(np.flatnonzero(inside)).to(self.device)
            steps = [tuple(part[index] for part in step) for step in window]
            memory = tuple(part[index] for part in window_memory)
            episodes = _scatter(episodes, index, self.rows.adapted(episodes.rows(index), steps, memory,
                                                                   create_graph=True))
        if (due & ~inside).any():
            columns, recorded = self.straddling[t]
            rows = [position.get(int(column)) for column in columns]
            picked = [i for i, row in enumerate(rows) if row is not None]
            if picked:
                index = torch.tensor([rows[i] for i in picked], device=self.device)
                episodes = _scatter(episodes, index, recorded.rows(torch.tensor(picked, device=self.device)))
        return episodes

    # -- one process's columns ---------------------------------------------------------------
    def block(self, first: int, end: int) -> SavnForward:
        """This forward cut to the columns [first, end) (a process's block: ``distributed``)."""
        part = SavnForward(self.policy, self.inputs, self.device, end - first)
        part.load_state(_mapped(lambda tensor: tensor[first:end].clone(), self.state()))
        return part

    def joined(self, states: list[dict]) -> SavnForward:
        """The forward of every process's columns from their ``state()``, in rank order."""
        whole = SavnForward(self.policy, self.inputs, self.device, sum(len(s["window_memory"][0]) for s in states))
        whole.load_state(_mapped(lambda *blocks: torch.cat(blocks), *states))
        return whole

    # -- resume --------------------------------------------------------------------------------
    def state(self) -> dict:
        """What a resumed training needs to go on with the same episodes."""
        return {"episodes": self.episodes.state(),
                "window": [list(step) for step in self.window],
                "window_memory": list(self.window_memory)}

    def cpu_state(self) -> dict:
        """``state()`` with every tensor on the CPU (to gather it from other processes)."""
        return _mapped(lambda tensor: tensor.cpu(), self.state())

    def load_state(self, state: dict) -> None:
        state = _mapped(lambda tensor: tensor.to(self.device), state)  # a resume file loads on the CPU
        self.episodes = SavnEpisodes.from_state(state["episodes"])
        self.window = deque((tuple(step) for step in state["window"]), maxlen=self.policy.config.adapt_every)
        self.window_memory = tuple(state["window_memory"])
        self._begin_rollout()


def _scatter(episodes: SavnEpisodes, index: torch.Tensor, rows: SavnEpisodes) -> SavnEpisodes:
    """``episodes`` with the rows ``index`` replaced by ``rows`` (differentiable)."""
    def put(full, part):
        out = full.clone()
        out[index] = part
        return out

    return episodes.mapped(put, rows)


def _where_rows(mask: np.ndarray, new: tuple, old: tuple, device) -> tuple:
    """(h, c) with ``new``'s rows where the bool mask [B] is set."""
    chosen = torch.from_numpy(mask).to(device)[:, None]
    return tuple(torch.where(chosen, n, o) for n, o in zip(new, old, strict=True))


def _mapped(function, *states):
    """``function`` on every tensor of a ``SavnForward.state()`` (nested dicts / lists), or
    on the same tensor of each of several such states."""
    first = states[0]
    if isinstance(first, dict):
        return {name: _mapped(function, *(state[name] for state in states)) for name in first}
    if isinstance(first, list):
        return [_mapped(function, *(state[i] for state in states)) for i in range(len(first))]
    return function(*states)
