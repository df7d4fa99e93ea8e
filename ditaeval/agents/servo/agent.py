"""``servo``: a hand-coded detection follower, the reference for how much learning adds.

It sees only what a detector and odometry give: the current frame's boxes (the largest
box of each class: centre and area, ``encoding.scene_box_features``), its own pose
(position, heading, camera horizon), its past actions and whether its last MoveAhead
failed. Never visibility, distances, paths or object positions. Per step, in order:

1. the target is detected: Done if its box area reaches the calibrated threshold of
   (target class, horizon) (``stop_rules.calibrate_box_thresholds`` on the train split,
   stored in a servo checkpoint); else turn toward the box until its centre is within
   ``centre_tolerance`` of the frame's middle, look down / up to keep it in frame, and
   walk; a blocked walk starts a detour (turn, walk), alternating sides and wider each
   time; after ``detours_before_exploring`` of them it explores (step 3) until it has
   entered ``explore_cells`` new cells, to get round what blocks it, then approaches again;
   a target lost from view (far boxes flicker) is followed along its last heading for
   ``remember_moves`` moves, then a scan looks for it;
2. a likely parent of the target (``c2p_top3.json``, for the scene's room) is detected and
   not yet close: go toward it the same way (it never takes Done there);
3. nothing: finish the current scan (a full turn at the start, and again after every
   ``scan_every`` new cells), else walk into a cell not visited yet, turning the fewest
   steps toward the nearest heading whose cell ahead is new and not known to be blocked.

Deterministic: it uses no draws, so its episodes do not depend on the batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ditaeval.agents.base import DECISION_INDEX, StepResult
from ditaeval.agents.judge.stop_rules import (
    BoxCalibration,
    horizon_index,
)
from ditaeval.agents.mjolnir.encoding import scene_box_features
from ditaeval.world.classes import CLASS_INDEX, c2p_top3
from ditaeval.world.scene import (
    DONE,
    GRID_STEP,
    LOOK_DOWN,
    LOOK_UP,
    MOVE_AHEAD,
    ROTATE_LEFT,
    ROTATE_RIGHT,
    ROTATIONS,
    Scene,
    move_rules,
)

SERVO_BOX_RULE = "largest"


@dataclass(frozen=True)
class ServoConfig:
    """The agent's hand-set constants (frame units: box centre x, y in [0, 1] of the frame)."""

    centre_tolerance: float = 0.25  # turn toward a box whose centre is further than this from 0.5
    look_down_below: float = 0.8  # at horizon 0, look down when the box centre is lower than this
    look_up_above: float = 0.15  # at horizon 30, look up when the box centre is higher than this
    parent_close_area: float = 0.12  # a parent box this large (area / 300^2) is reached
    scan_every: int = 6  # new cells walked between two full turns
    remember_moves: int = 10  # moves toward a lost target's last heading before a new scan
    detours_before_exploring: int = 2  # failed detours, then explore to get round the obstacle
    explore_cells: int = 4  # new cells entered while exploring before approaching again


@dataclass
class _Memory:
    """One slot's episode memory (pose-based, as odometry would give)."""

    scene: Scene
    target: int
    parents: list[int]
    prev_state: int = -1
    prev_action: int = -1
    visited: set = field(default_factory=set)  # (x, z) cells, in grid steps
    blocked: set = field(default_factory=set)  # (x, z, heading) where MoveAhead failed
    queue: list = field(default_factory=list)  # the rest of a scan (full turn)
    detour: list = field(default_factory=list)  # the rest of a detour round a failed move
    new_cells: int = 0  # cells entered since the last scan
    detours: int = 0
    exploring: int = 0  # new cells still to enter before approaching the target again
    goal_heading: int = -1  # heading toward the target when last seen (-1: none)
    moves_since_seen: int = 0


def _cell(scene: Scene, state: int) -> tuple[int, int]:
    x, z = scene.state_xz[state]
    return int(round(float(x) / GRID_STEP)), int(round(float(z) / GRID_STEP))


def _ahead(cell: tuple[int, int], heading: int) -> tuple[int, int]:
    """The cell a MoveAhead on ``heading`` would reach (the world's motion rule)."""
    x, z, _, _ = move_rules(cell[0] * GRID_STEP, cell[1] * GRID_STEP, heading, 0)[MOVE_AHEAD]
    return int(round(x / GRID_STEP)), int(round(z / GRID_STEP))


def _turns_toward(heading: int, wanted: int) -> int:
    """Signed 45-degree turns from ``heading`` to ``wanted`` (right positive, fewest)."""
    steps = ((wanted - heading) // 45) % len(ROTATIONS)
    return steps if steps <= len(ROTATIONS) // 2 else steps - len(ROTATIONS)


class ServoAgent:
    """The hand-coded reference behind the batched ``Agent`` protocol (decision ``policy``)."""

    name = "servo"

    def __init__(self, num_slots: int, calibration: BoxCalibration,
                 config: ServoConfig = ServoConfig()):
        self.num_slots = num_slots
        self.calibration = calibration
        self.config = config
        self.memory: list[_Memory | None] = [None] * num_slots
        self._parents = c2p_top3()

    def reset(self, slots, episodes, scenes) -> None:
        for slot, spec, scene in zip(np.asarray(slots).tolist(), episodes, scenes, strict=True):
            horizon_index(np.unique(scene.state_horizon))  # refuse unknown horizons at reset
            parents = [CLASS_INDEX[name] for name in
                       self._parents.get(scene.room, {}).get(spec.target, []) if name in CLASS_INDEX]
            memory = _Memory(scene=scene, target=CLASS_INDEX[spec.target], parents=parents)
            memory.queue = [ROTATE_RIGHT] * (len(ROTATIONS) - 1)  # a full turn first
            self.memory[slot] = memory

    def act(self, slots, states, uniforms) -> StepResult:
        actions = np.array([self._step(self.memory[slot], int(state)) for slot, state in
                            zip(np.asarray(slots).tolist(), np.asarray(states).tolist(), strict=True)],
                           dtype=np.int64)
        batch = len(actions)
        return StepResult(action=actions, p_lambda=np.full(batch, np.nan), p_d=np.full(batch, np.nan),
                          decision=np.full(batch, DECISION_INDEX["policy"], dtype=np.int8),
                          policy_action=actions.copy())

    # -- one slot, one step ------------------------------------------------------------------
    def _step(self, memory: _Memory, state: int) -> int:
        self._observe_motion(memory, state)
        action = self._decide(memory, state)
        memory.prev_state, memory.prev_action = state, action
        return action

    def _observe_motion(self, memory: _Memory, state: int) -> None:
        scene = memory.scene
        cell, heading = _cell(scene, state), int(scene.state_rotation[state])
        if memory.prev_action == MOVE_AHEAD and state == memory.prev_state:
            memory.blocked.add((*cell, heading))
        if cell not in memory.visited:
            memory.visited.add(cell)
            memory.new_cells += 1
            memory.exploring = max(memory.exploring - 1, 0)

    def _decide(self, memory: _Memory, state: int) -> int:
        scene, config = memory.scene, self.config
        boxes = scene_box_features(scene, SERVO_BOX_RULE).features(np.array([state]))[0]
        horizon = int(scene.state_horizon[state])
        target = boxes[memory.target]
        if target[0] > 0:
            limit = self.calibration.thresholds[memory.target, horizon_index(np.array([horizon]))[0]]
            if target[3] >= limit:
                return DONE
        if memory.detour:  # finish a detour even with the target in view
            return memory.detour.pop(0)
        if memory.exploring > 0:  # stuck behind something: walk into new cells for a while
            return self._explore(memory, state, horizon)
        if target[0] > 0:
            memory.queue.clear()  # no scan needed any more
            memory.goal_heading = _box_heading(int(scene.state_rotation[state]), float(target[1]))
            memory.moves_since_seen = 0
            return self._approach(memory, state, target, horizon)
        if memory.goal_heading >= 0:  # lost sight of it (far boxes flicker): keep its heading
            if memory.moves_since_seen < config.remember_moves:
                return self._head_for(memory, state, memory.goal_heading)
            memory.goal_heading = -1
            memory.queue = [ROTATE_RIGHT] * (len(ROTATIONS) - 1)  # then look around
        if memory.queue:
            return memory.queue.pop(0)
        seen = [p for p in memory.parents if boxes[p, 0] > 0 and boxes[p, 3] < config.parent_close_area]
        if seen:
            nearest = max(seen, key=lambda p: boxes[p, 3])
            return self._approach(memory, state, boxes[nearest], horizon)
        if memory.new_cells >= config.scan_every:
            memory.new_cells = 0
            memory.queue = [ROTATE_RIGHT] * (len(ROTATIONS) - 1)
            return memory.queue.pop(0)
        return self._explore(memory, state, horizon)

    def _approach(self, memory: _Memory, state: int, box: np.ndarray, horizon: int) -> int:
        """Turn toward ``box`` ([detected, x_c, y_c, area]), keep it in frame, walk to it."""
        config = self.config
        x_centre, y_centre = float(box[1]), float(box[2])
        # Never undo the last turn at once: a box near the tolerance would swing from one
        # side to the other (a 45-degree turn moves it further than the tolerance band).
        if x_centre < 0.5 - config.centre_tolerance and memory.prev_action != ROTATE_RIGHT:
            return ROTATE_LEFT
        if x_centre > 0.5 + config.centre_tolerance and memory.prev_action != ROTATE_LEFT:
            return ROTATE_RIGHT
        if horizon == 0 and y_centre > config.look_down_below:
            return LOOK_DOWN
        if horizon > 0 and y_centre < config.look_up_above:
            return LOOK_UP
        return self._walk(memory, state)

    def _head_for(self, memory: _Memory, state: int, wanted: int) -> int:
        """Turn toward heading ``wanted`` (fewest turns), then walk (counting the moves)."""
        turns = _turns_toward(int(memory.scene.state_rotation[state]), wanted)
        if turns:
            return ROTATE_RIGHT if turns > 0 else ROTATE_LEFT
        memory.moves_since_seen += 1
        return self._walk(memory, state)

    def _walk(self, memory: _Memory, state: int) -> int:
        """MoveAhead, or a detour where it failed before: turn and walk, alternating sides,
        wider and longer after each failed try (1-3 turns of 45 degrees, 1-3 moves)."""
        scene = memory.scene
        cell, heading = _cell(scene, state), int(scene.state_rotation[state])
        if (*cell, heading) not in memory.blocked:
            return MOVE_AHEAD
        memory.detours += 1
        if memory.detours % self.config.detours_before_exploring == 0:
            memory.exploring = self.config.explore_cells
            return self._explore(memory, state, int(scene.state_horizon[state]))
        width = min(1 + (memory.detours - 1) // 2, 3)
        turn = ROTATE_RIGHT if memory.detours % 2 else ROTATE_LEFT
        memory.detour = [turn] * (width - 1) + [MOVE_AHEAD] * width
        return turn

    def _explore(self, memory: _Memory, state: int, horizon: int) -> int:
        scene = memory.scene
        if horizon > 0:
            return LOOK_UP  # explore looking ahead; look down only to follow a box
        cell, heading = _cell(scene, state), int(scene.state_rotation[state])
        options = [(abs(_turns_toward(heading, wanted)), _turns_toward(heading, wanted))
                   for wanted in ROTATIONS
                   if (*cell, wanted) not in memory.blocked and _ahead(cell, wanted) not in memory.visited]
        if not options:  # everything around is visited: walk on unless blocked
            return MOVE_AHEAD if (*cell, heading) not in memory.blocked else ROTATE_RIGHT
        _, turns = min(options)
        if turns == 0:
            return MOVE_AHEAD
        return ROTATE_RIGHT if turns > 0 else ROTATE_LEFT


def _box_heading(heading: int, x_centre: float) -> int:
    """The 45-degree heading nearest to a box's bearing (a 90-degree pinhole frame)."""
    bearing = np.rad2deg(np.arctan(2.0 * (x_centre - 0.5)))
    return int((heading + 45 * round(bearing / 45)) % 360)
