"""Evaluation's table of the GCN's detection-only term, one row per detection pattern.

(Of MJOLNIR-o's and MJOLNIR-r's ``ObjectGraph``; Scene Prior's whole GCN, which reads the
detections alone, uses the same table with its own ``compute``.)

The first three GCN layers and the detection-only part of the last one depend on the
detection vector alone (``networks.py``), and evaluation's weights stay fixed, so every
distinct pattern is computed once and a step only gathers rows. A scene is registered once
(``add_scene``: the pattern id of each of its states and of the states its five moves lead
to, one dict lookup per state of the scene, none per step); ``scene_parts(keys, states)``
(or ``parts(ids)`` for pattern ids) computes the patterns among the rows' not yet computed
in one batched call of ``ObjectGraph.invariant_detection_part`` (a row's values do not
depend on the batch, so neither the order episodes run in nor the batch size can change a
number) and gathers. That call works in blocks of ``MIN_INVARIANT_ROWS`` patterns; the
free rows of the last block, padding otherwise, compute patterns met one step ahead
(``ahead``), so they are ready when the episodes get there. The computed rows are
dropped when the weights change (a training run validates the same agent between
optimiser steps).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from ditaeval.agents.mjolnir.networks import MIN_INVARIANT_ROWS, ObjectGraph, weights_version
from ditaeval.world.scene import DONE, Scene


class DetectionPartTable:
    """Detection patterns met so far (float32 [P, N]) and their rows [P, width].

    ``module``: the network whose weights the rows come from (they are recomputed when
    they change); ``compute``: patterns [U, N] -> rows [U, width], each row bitwise the
    same whatever other rows share the call (default: ``module.invariant_detection_part``,
    width N)."""

    def __init__(self, module: ObjectGraph | nn.Module,
                 compute: Callable[[torch.Tensor], torch.Tensor] | None = None, width: int | None = None):
        self.module = module
        # The default looks the method up at each call: a replaced one (tests) is the one used.
        self._compute = compute or (lambda patterns: self.module.invariant_detection_part(patterns))
        self._index: dict[bytes, int] = {}
        self._patterns = np.zeros((0, 0), dtype=np.float32)  # [P, N], N from the first scene registered
        device = next(module.parameters()).device
        self._parts = torch.zeros(0, module.config.num_classes if width is None else width, device=device)
        self._computed = np.zeros(0, dtype=bool)
        self._version: tuple | None = None
        # Per scene registered (in key order, stacked): the pattern id of each state and of
        # the five moves' next states; a state's row is _state_offset[its key] + its id.
        self._scene_keys: dict[str, int] = {}
        self._state_offset: list[int] = []
        self._state_pattern = np.zeros(0, dtype=np.int64)  # [sum S]
        self._state_moves = np.zeros((0, DONE), dtype=np.int64)  # [sum S, 5] local next-state ids

    def add_scene(self, scene: Scene) -> int:
        """The scene's key for ``scene_parts`` (by name), registering its states' detection
        patterns (``scene.detected``) and moves (``scene.next_state``) the first time."""
        if scene.name not in self._scene_keys:
            self._scene_keys[scene.name] = len(self._scene_keys)
            self._state_offset.append(len(self._state_pattern))
            self._state_pattern = np.concatenate([self._state_pattern, self.register(scene.detected)])
            self._state_moves = np.concatenate([self._state_moves, scene.next_state[:, :DONE]])
        return self._scene_keys[scene.name]

    def scene_parts(self, keys: np.ndarray, states: np.ndarray) -> torch.Tensor:
        """float32 [B, width]: the rows of states [B] (int64 ids) of the scenes ``keys`` [B]
        (from ``add_scene``); the patterns one move on fill the free rows of what is
        computed now."""
        offsets = np.asarray(self._state_offset, dtype=np.int64)[keys]
        one_move_on = offsets[:, None] + self._state_moves[offsets + states]  # [B, 5]
        return self.parts(self._state_pattern[offsets + states], ahead=self._state_pattern[one_move_on.reshape(-1)])

    def register(self, detected: np.ndarray) -> np.ndarray:
        """int64 [S]: the pattern id of each row of ``detected`` (bool [S, N]), adding the
        patterns not seen before (a dict over the rows' bytes: faster than sorting them)."""
        known = len(self._index)
        if not len(self._patterns):
            self._patterns = np.zeros((0, detected.shape[1]), dtype=np.float32)
        ids = np.array([self._index.setdefault(row.tobytes(), len(self._index))
                        for row in np.ascontiguousarray(detected, dtype=bool)], dtype=np.int64)
        added, first_row = np.unique(ids[ids >= known], return_index=True)
        if len(added):
            rows = detected[np.flatnonzero(ids >= known)[first_row]].astype(np.float32)
            self._patterns = np.concatenate([self._patterns, rows])
            self._parts = torch.cat([self._parts, self._parts.new_zeros(len(added), self._parts.shape[1])])
            self._computed = np.concatenate([self._computed, np.zeros(len(added), dtype=bool)])
        return ids

    def parts(self, ids: np.ndarray, ahead: np.ndarray | None = None) -> torch.Tensor:
        """float32 [B, width]: the rows of the pattern ids [B] (no gradients).

        ahead: pattern ids likely needed soon; those not computed yet fill the free rows of
        the last block of patterns computed now (lowest ids first).
        """
        version = weights_version(self.module)
        if version != self._version:
            self._computed[:] = False
            self._version = version
        missing = np.unique(ids[~self._computed[ids]])
        free = -len(missing) % MIN_INVARIANT_ROWS
        if free and ahead is not None:
            upcoming = np.setdiff1d(ahead[~self._computed[ahead]], missing)
            missing = np.concatenate([missing, upcoming[:free]])
        device = self._parts.device
        if len(missing):
            with torch.no_grad():
                patterns = torch.from_numpy(self._patterns[missing]).to(device)
                self._parts[torch.from_numpy(missing).to(device)] = self._compute(patterns)
            self._computed[missing] = True
        return self._parts[torch.from_numpy(ids).to(device)]
