"""The in-memory form of one offline scene, laid out for batched code.

States are integer ids ``0..S-1`` (sorted by x, z, rotation, horizon); every per-state
quantity is an array indexed by state id, so a batch of episodes advances with one
fancy-indexing operation (``next_state[states, actions]``).
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ditaeval.world.classes import NUM_CLASSES

if TYPE_CHECKING:
    import networkx as nx

# Actions, in the original order; index 5 is Done.
ACTIONS: tuple[str, ...] = ("MoveAhead", "RotateLeft", "RotateRight", "LookUp", "LookDown", "Done")
MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT, LOOK_UP, LOOK_DOWN, DONE = range(6)
NUM_ACTIONS = len(ACTIONS)
FRAME_SIZE = 300  # objects_bb boxes are pixels of a 300x300 frame
GRID_STEP = 0.25  # metres
ROTATIONS = tuple(range(0, 360, 45))
HORIZONS = (0, 30)


def state_key(x: float, z: float, rotation: int, horizon: int) -> str:
    """The offline data's state key, e.g. ``-1.50|4.50|180|0``."""
    return f"{x:.2f}|{z:.2f}|{int(rotation)}|{int(horizon)}"


def move_rules(x: float, z: float, rotation: int, horizon: int) -> list[tuple[float, float, int, int]]:
    """Where each of the five movement actions would lead, before checking the graph.

    MoveAhead on heading r moves 0.25 m along (sin r, cos r), rounded to the grid, so a
    diagonal heading moves 0.25 m in both x and z. Rotations turn by 45 degrees; LookUp
    30 -> 0 and LookDown 0 -> 30 (other looks lead outside the state set).
    """
    radians = np.deg2rad(rotation)
    dx = GRID_STEP * float(np.round(np.sin(radians)))
    dz = GRID_STEP * float(np.round(np.cos(radians)))
    return [
        (x + dx, z + dz, rotation, horizon),
        (x, z, (rotation - 45) % 360, horizon),
        (x, z, (rotation + 45) % 360, horizon),
        (x, z, rotation, horizon - 30),
        (x, z, rotation, horizon + 30),
    ]


class FrameFeatures:
    """Per-state frame feature vectors of an hdf5 file (state key -> array), as one array.

    ``get(state_ids)`` returns float32 ``[len(state_ids), dim]`` (maps are flattened). The
    first ``get`` reads every state's row once (each checked: width ``dim``, the first
    state's, and finite; else a one-line error) into one ``[S, dim]`` array, so a step
    costs an index instead of an hdf5 read per new state. With ``array_path`` the array is
    also written there (``.npy``, atomically) and memory-mapped: a later process maps it
    (``mapped``) instead of reading thousands of hdf5 keys, and only the rows it touches
    are resident.
    """

    def __init__(self, path: Path, state_keys: tuple[str, ...], dim: int,
                 array_path: Path | None = None):
        self.path = Path(path)
        self.state_keys = state_keys
        self.dim = int(dim)
        self.array_path = None if array_path is None else Path(array_path)
        self._rows: np.ndarray | None = None

    @classmethod
    def mapped(cls, path: Path, state_keys: tuple[str, ...], array_path: Path) -> FrameFeatures | None:
        """The features of ``path`` from the array file a previous ``get`` wrote, or None when
        that file is missing, unreadable or not float32 [S, dim] (then it is rebuilt)."""
        rows = _map_array(array_path, len(state_keys))
        if rows is None:
            return None
        features = cls(path, state_keys, rows.shape[1], array_path)
        features._rows = rows
        return features

    def get(self, state_ids) -> np.ndarray:
        ids = np.asarray(state_ids, dtype=np.int64).reshape(-1)
        out = np.array(self._all_rows()[ids], dtype=np.float32)
        self._require_finite(out, ids)  # an edited array file; the hdf5 rows were checked
        return out

    def _all_rows(self) -> np.ndarray:
        """float32 [S, dim]: every state's row, read (or mapped) on first use."""
        if self._rows is None:
            self._rows = self._read_all()
        return self._rows

    def _require_finite(self, rows: np.ndarray, ids: np.ndarray) -> None:
        """Refuse ``rows`` [n, dim] (of the states ``ids`` [n]) if one holds NaN or inf."""
        finite = np.isfinite(rows).all(axis=1)
        if not finite.all():
            bad = self.state_keys[int(ids[np.argmin(finite)])]
            raise self._error(f"the features of state {bad} hold NaN or infinite values")

    @classmethod
    def from_rows(cls, path: Path, state_keys: tuple[str, ...], rows: np.ndarray,
                  array_path: Path | None = None) -> FrameFeatures:
        """The features of ``path`` from the rows just written to it (float32 [S, dim], in
        ``state_keys`` order), kept as ``get`` keeps what it reads: a scene built in this
        process is not read back key by key. Rows that are not finite are refused."""
        rows = np.ascontiguousarray(rows, dtype=np.float32)
        features = cls(path, state_keys, rows.shape[-1], array_path)
        if rows.ndim != 2 or rows.shape[0] != len(state_keys):
            raise features._error(f"feature rows of shape {rows.shape} for {len(state_keys)} states")
        features._require_finite(rows, np.arange(len(state_keys)))
        features._rows = features._kept(rows)
        return features

    def _read_all(self) -> np.ndarray:
        import h5py

        rows = np.empty((len(self.state_keys), self.dim), dtype=np.float32)
        try:
            with h5py.File(self.path, "r") as handle:
                for state, key in enumerate(self.state_keys):
                    rows[state] = self._checked_row(handle, key)
        except OSError as err:
            raise self._error(f"not a readable hdf5 file ({err})") from None
        return self._kept(rows)

    def _kept(self, rows: np.ndarray) -> np.ndarray:
        """``rows`` [S, dim], also written to ``array_path`` (when set) and mapped from it."""
        if self.array_path is None:
            return rows
        from ditaeval.io import atomic_write_bytes

        buffer = io.BytesIO()
        np.save(buffer, rows)
        atomic_write_bytes(self.array_path, buffer.getvalue())
        mapped = _map_array(self.array_path, len(self.state_keys))
        return rows if mapped is None else mapped

    def _checked_row(self, handle, key: str) -> np.ndarray:
        try:
            row = np.asarray(handle[key], dtype=np.float32).reshape(-1)
        except (OSError, TypeError, ValueError, KeyError) as err:
            raise self._error(f"the features of state {key} are unreadable ({err})") from None
        if row.size != self.dim:
            raise self._error(f"state {key} has {row.size} features, the first state {self.dim}; "
                              f"every state needs the same width")
        if not np.isfinite(row).all():
            raise self._error(f"the features of state {key} hold NaN or infinite values")
        return row

    def _error(self, message: str):
        from ditaeval.errors import DitaevalError

        return DitaevalError(f"{self.path}: {message}")

    def content_hash(self) -> str:
        """sha256 of the rows by content (their width and every float32 value): features
        changed in the hdf5 file or in the kept array give another hash."""
        digest = hashlib.sha256(f"frames:{self.dim}\n".encode())
        digest.update(np.ascontiguousarray(self._all_rows(), dtype=np.float32).data)
        return digest.hexdigest()

    def close(self) -> None:
        """Let go of the rows (they are read or mapped again by the next ``get``)."""
        if self.array_path is not None:
            self._rows = None

    def __getstate__(self):  # picklable for worker processes: they map or read it again
        state = self.__dict__.copy()
        state["_rows"] = None
        return state


def _map_array(path: Path, num_states: int) -> np.ndarray | None:
    """The float32 [num_states, dim] array of a ``.npy`` file, memory-mapped read-only, or
    None when it is missing or another shape or type."""
    try:
        rows = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError, EOFError):
        return None
    if rows.dtype != np.float32 or rows.ndim != 2 or rows.shape[0] != num_states or rows.shape[1] < 1:
        return None
    return rows


@dataclass(eq=False)
class Scene:
    """One scene of offline data. Shapes: S states, G grid points, I instances, B boxes.

    Attributes
    ----------
    state_keys:     S keys ``"x|z|rotation|horizon"``
    state_xz:       float32 [S, 2], metres
    state_rotation: int16 [S], degrees in {0, 45, ..., 315}
    state_horizon:  int16 [S], degrees in {0, 30}
    state_grid:     int32 [S], index into ``grid_xyz``
    grid_xyz:       float32 [G, 3], reachable positions (metres)
    next_state:     int32 [S, 6], state after each action; blocked moves and Done stay
    object_ids:     I objectIds ``Type|+x.xx|+y.yy|+z.zz`` (sorted)
    instance_class: int16 [I], class index (-1: type not among the 101 classes)
    instance_xyz:   float32 [I, 3], position parsed from the id (metres)
    visible:        bool [S, I], instance visible in the state (visible_object_map)
    box_offsets:    int64 [S + 1], CSR offsets into the box arrays per state
    box_class:      int16 [B], class index of each detected box (boxes of unknown types dropped)
    box_xyxy:       int16 [B, 4], pixels on the 300x300 frame, x1 <= x2, y1 <= y2
    frame_features: lazy per-state features, or None when the scene has none
    """

    name: str
    room: str
    state_keys: tuple[str, ...]
    state_xz: np.ndarray
    state_rotation: np.ndarray
    state_horizon: np.ndarray
    state_grid: np.ndarray
    grid_xyz: np.ndarray
    next_state: np.ndarray
    object_ids: tuple[str, ...]
    instance_class: np.ndarray
    instance_xyz: np.ndarray
    visible: np.ndarray
    box_offsets: np.ndarray
    box_class: np.ndarray
    box_xyxy: np.ndarray
    folder: Path | None = None
    source_hash: str = ""
    frame_features: FrameFeatures | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def num_states(self) -> int:
        return len(self.state_keys)

    @property
    def num_instances(self) -> int:
        return len(self.object_ids)

    @cached_property
    def key_to_id(self) -> dict[str, int]:
        return {key: index for index, key in enumerate(self.state_keys)}

    def state_id(self, key: str) -> int:
        from ditaeval.errors import DitaevalError

        try:
            return self.key_to_id[key]
        except KeyError:
            raise DitaevalError(f"{self.name}: no state {key!r}") from None

    @cached_property
    def box_state(self) -> np.ndarray:
        """int32 [B]: the state each box belongs to."""
        counts = np.diff(self.box_offsets)
        return np.repeat(np.arange(self.num_states, dtype=np.int32), counts)

    @cached_property
    def detected(self) -> np.ndarray:
        """bool [S, N]: the class has at least one box (objects_bb) in the state."""
        out = np.zeros((self.num_states, NUM_CLASSES), dtype=bool)
        out[self.box_state, self.box_class] = True
        return out

    @cached_property
    def visible_class(self) -> np.ndarray:
        """bool [S, N]: some instance of the class is visible in the state."""
        out = np.zeros((self.num_states, NUM_CLASSES), dtype=bool)
        known = self.instance_class >= 0
        states, instances = np.nonzero(self.visible[:, known])
        out[states, self.instance_class[known][instances]] = True
        return out

    @cached_property
    def present_classes(self) -> np.ndarray:
        """int array of class indices with at least one instance in the scene."""
        return np.unique(self.instance_class[self.instance_class >= 0])

    def boxes_of(self, state: int) -> dict[int, np.ndarray]:
        """Boxes of one state: class index -> int16 [k, 4]."""
        low, high = self.box_offsets[state], self.box_offsets[state + 1]
        classes = self.box_class[low:high]
        boxes = self.box_xyxy[low:high]
        return {int(c): boxes[classes == c] for c in np.unique(classes)}

    def content_hash(self) -> str:
        """sha256 of everything an episode in the scene reads, by content: every array and
        string of the scene and its frame features (``FrameFeatures.content_hash``). Data
        changed in place (a cached array, a feature file) gets another hash; the source
        hash alone covers the scene's JSON files only."""
        if "content_hash" not in self._cache:
            digest = hashlib.sha256()
            for name in CONTENT_FIELDS:
                value = getattr(self, name)
                if isinstance(value, np.ndarray):
                    digest.update(f"{name}:{value.dtype.str}:{value.shape}\n".encode())
                    digest.update(np.ascontiguousarray(value).data)
                else:
                    digest.update(f"{name}:{json.dumps(value)}\n".encode())
            frames = "none" if self.frame_features is None else self.frame_features.content_hash()
            digest.update(f"frame_features:{frames}".encode())
            self._cache["content_hash"] = digest.hexdigest()
        return self._cache["content_hash"]

    def graph(self) -> nx.DiGraph:
        """The navigation graph: an edge for every action that changes the state."""
        import networkx as nx  # here: the command line imports this module before checking arguments

        graph = nx.DiGraph()
        graph.add_nodes_from(range(self.num_states))
        sources = np.repeat(np.arange(self.num_states), 5)
        targets = self.next_state[:, :5].reshape(-1)
        moved = sources != targets
        graph.add_edges_from(zip(sources[moved].tolist(), targets[moved].tolist(), strict=True))
        return graph

    def keyed_graph(self) -> nx.DiGraph:
        """The navigation graph with state keys as nodes (the form of graph.json)."""
        import networkx as nx

        return nx.relabel_nodes(self.graph(), dict(enumerate(self.state_keys)))


CONTENT_FIELDS = tuple(f.name for f in fields(Scene)
                       if f.name not in {"folder", "source_hash", "frame_features", "_cache"})
"""The fields of a scene that are its data (``Scene.content_hash``, the scene cache)."""
