"""Reader for AI2-THOR offline data (``thor_v1_offline_data/FloorPlanN/``).

``parse_scene`` reads the JSON files, validates them and builds a :class:`Scene`;
``load_scene`` does the same through the binary cache (``ditaeval.world.cache``).
Every problem in the data is reported as a one-line :class:`DitaevalError` naming the
file and what is wrong. Nothing here unpickles anything.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.io import sha256_bytes
from ditaeval.world.classes import CLASS_INDEX, room_of
from ditaeval.world.scene import (
    FRAME_SIZE,
    HORIZONS,
    ROTATIONS,
    FrameFeatures,
    Scene,
    move_rules,
    state_key,
)

REQUIRED_FILES = ("graph.json", "grid.json", "visible_object_map.json", "objects_bb.json")
# Frame features: the real ResNet-18 maps, else the built-in world's own vectors.
FEATURE_FILES = ("resnet18_featuremap.hdf5", "frame_features.hdf5")


def _load_json(folder: Path, name: str):
    path = folder / name
    if not path.is_file():
        raise DitaevalError(f"{path}: file missing; a scene folder needs {', '.join(REQUIRED_FILES)}")
    raw = path.read_bytes()
    try:
        return json.loads(raw), raw
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DitaevalError(f"{path}: malformed JSON ({err}); re-extract or re-export the scene") from None
    except RecursionError:  # json's parser recurses once per nesting level
        raise DitaevalError(f"{path}: JSON nested too deeply to be scene data; re-extract or "
                            f"re-export the scene") from None


def parse_key(key: str, where: str) -> tuple[float, float, int, int]:
    parts = key.split("|") if isinstance(key, str) else []
    try:
        x, z, rotation, horizon = float(parts[0]), float(parts[1]), int(parts[2]), int(parts[3])
    except (ValueError, IndexError):
        raise DitaevalError(f"{where}: {key!r} is not a state key like -1.50|4.50|180|0") from None
    if len(parts) != 4 or rotation not in ROTATIONS or horizon not in HORIZONS:
        raise DitaevalError(f"{where}: state key {key!r} has a rotation or horizon outside the grid")
    return x, z, rotation, horizon


def parse_object_id(object_id: str, where: str) -> tuple[str, tuple[float, float, float]]:
    """``Sofa|-03.33|+00.02|+03.63`` -> ("Sofa", (-3.33, 0.02, 3.63))."""
    parts = object_id.split("|") if isinstance(object_id, str) else []
    try:
        position = (float(parts[1]), float(parts[2]), float(parts[3]))
    except (ValueError, IndexError):
        raise DitaevalError(f"{where}: {object_id!r} is not an objectId like Sofa|-03.33|+00.02|+03.63") from None
    if not parts[0] or not all(math.isfinite(v) for v in position):
        raise DitaevalError(f"{where}: objectId {object_id!r} has no type or a bad position")
    return parts[0], position


def source_hash(folder: Path) -> str:
    """Content hash of a scene's JSON files (the cache key)."""
    parts = []
    for name in REQUIRED_FILES:
        path = folder / name
        if not path.is_file():
            raise DitaevalError(f"{path}: file missing; a scene folder needs {', '.join(REQUIRED_FILES)}")
        parts.append(f"{name}:{sha256_bytes(path.read_bytes())}")
    return sha256_bytes("\n".join(parts).encode())


def parse_scene(folder: str | Path, name: str | None = None, array_dir: Path | None = None,
                written: dict[str, tuple[list[str], np.ndarray]] | None = None) -> Scene:
    """Read and validate one scene folder. ``name`` defaults to the folder's name;
    ``array_dir``: where its frame features are kept as one array; ``written``: feature rows
    just written to the folder, not read back (both ``attach_frame_features``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DitaevalError(f"{folder}: no such scene folder")
    name = name or folder.name
    room = room_of(name)
    # All four files are read before any is validated, so a missing file is named first.
    (graph_doc, grid_doc, visible_doc, boxes_doc), digest = _read_documents(folder)
    graph_where = folder / "graph.json"
    node_keys, edge_keys = _graph_lists(graph_doc, graph_where)
    state_keys, parsed = _canonical_states(node_keys, graph_where)
    key_to_id = {key: index for index, key in enumerate(state_keys)}
    edges = _edge_ids(edge_keys, key_to_id, graph_where)
    next_state = _transition_table(state_keys, parsed, key_to_id, edges, graph_where)
    coords = np.array([parsed[k] for k in state_keys], dtype=np.float64)
    grid_xyz, state_grid = _grid(grid_doc, coords, state_keys, folder / "grid.json")
    object_ids, instance_class, instance_xyz, visible = _visibility(
        visible_doc, key_to_id, folder / "visible_object_map.json")
    box_offsets, box_class, box_xyxy = _boxes(boxes_doc, key_to_id, folder / "objects_bb.json")
    scene = Scene(
        name=name,
        room=room,
        state_keys=state_keys,
        state_xz=coords[:, :2].astype(np.float32),
        state_rotation=coords[:, 2].astype(np.int16),
        state_horizon=coords[:, 3].astype(np.int16),
        state_grid=state_grid,
        grid_xyz=grid_xyz,
        next_state=next_state,
        object_ids=object_ids,
        instance_class=instance_class,
        instance_xyz=instance_xyz,
        visible=visible,
        box_offsets=box_offsets,
        box_class=box_class,
        box_xyxy=box_xyxy,
        folder=folder,
        source_hash=digest,
    )
    attach_frame_features(scene, array_dir, written)
    return scene


def _read_documents(folder: Path) -> tuple[list, str]:
    """The parsed REQUIRED_FILES documents, in that order, and their content hash."""
    docs, raws = [], []
    for filename in REQUIRED_FILES:
        doc, raw = _load_json(folder, filename)
        docs.append(doc)
        raws.append(raw)
    digest = sha256_bytes(
        "\n".join(f"{n}:{sha256_bytes(r)}" for n, r in zip(REQUIRED_FILES, raws, strict=True)).encode()
    )
    return docs, digest


def _graph_lists(graph_doc, where: Path) -> tuple[list, list[tuple]]:
    """The node keys and the (source, target) key pairs of a networkx node-link graph."""
    if not isinstance(graph_doc, dict) or "nodes" not in graph_doc:
        raise DitaevalError(f"{where}: not a networkx node-link graph (no 'nodes')")
    links = graph_doc.get("links", graph_doc.get("edges"))
    if not isinstance(links, list) or not isinstance(graph_doc["nodes"], list):
        raise DitaevalError(f"{where}: not a networkx node-link graph (no 'links' list)")
    try:
        node_keys = [node["id"] for node in graph_doc["nodes"]]
        edge_keys = [(link["source"], link["target"]) for link in links]
    except (TypeError, KeyError):
        raise DitaevalError(f"{where}: a node lacks 'id' or a link lacks 'source'/'target'") from None
    named = [key for key in node_keys + [k for edge in edge_keys for k in edge] if not isinstance(key, str)]
    if named:
        raise DitaevalError(f"{where}: {json.dumps(named[0])[:40]} names a state; state keys are strings "
                            f"like -1.50|4.50|180|0")
    if not node_keys:
        raise DitaevalError(f"{where}: the graph has no states")
    return node_keys, edge_keys


def _canonical_states(node_keys: list,
                      where: Path) -> tuple[tuple[str, ...], dict[str, tuple[float, float, int, int]]]:
    """The state keys in canonical order and each key's parsed (x, z, rotation, horizon)."""
    parsed = {key: parse_key(key, str(where)) for key in node_keys}
    if len(parsed) != len(node_keys):
        raise DitaevalError(f"{where}: a state appears twice among the nodes")
    # Canonical state order: by position, then rotation, then horizon.
    state_keys = tuple(sorted(parsed, key=lambda k: parsed[k]))
    for key in state_keys:  # keys must be in canonical format so lookups by rule match
        x, z, rotation, horizon = parsed[key]
        if state_key(x, z, rotation, horizon) != key:
            raise DitaevalError(f"{where}: state key {key!r} is not in the format x.xx|z.zz|rot|hor")
    return state_keys, parsed


def _edge_ids(edge_keys: list[tuple], key_to_id: dict[str, int], where: Path) -> set[tuple[int, int]]:
    """The graph's links as (source, target) state ids."""
    edges = set()
    for source, target in edge_keys:
        if source not in key_to_id or target not in key_to_id:
            raise DitaevalError(f"{where}: link {source!r} -> {target!r} names a state that is not a node")
        edges.add((key_to_id[source], key_to_id[target]))
    return edges


def _transition_table(state_keys: tuple[str, ...], parsed: dict[str, tuple], key_to_id: dict[str, int],
                      edges: set[tuple[int, int]], where: Path) -> np.ndarray:
    """int32 [S, 6]: the state after each action, by the move rules where the graph has the link.

    Every link of the graph must be one of these moves.
    """
    num_states = len(state_keys)
    next_state = np.repeat(np.arange(num_states, dtype=np.int32)[:, None], 6, axis=1)
    explained = set()
    for sid, key in enumerate(state_keys):
        for action, candidate in enumerate(move_rules(*parsed[key])):
            target = key_to_id.get(state_key(*candidate))
            if target is not None and (sid, target) in edges:
                next_state[sid, action] = target
                explained.add((sid, target))
    unexplained = edges - explained
    if unexplained:
        source, target = sorted(unexplained)[0]
        raise DitaevalError(
            f"{where}: link {state_keys[source]} -> {state_keys[target]} is not a move the "
            f"navigation rules allow ({len(unexplained)} such links)"
        )
    return next_state


def _grid(grid_doc, coords: np.ndarray, state_keys: tuple[str, ...], where: Path) -> tuple[np.ndarray, np.ndarray]:
    """grid_xyz float32 [G, 3] (metres) and state_grid int32 [S], the grid point of each state.

    ``coords`` is float64 [S, 4]: x, z (metres), rotation, horizon (degrees) per state.
    """
    try:
        grid_xyz = np.array([[p["x"], p["y"], p["z"]] for p in grid_doc], dtype=np.float32)
    except (TypeError, KeyError, ValueError):
        raise DitaevalError(f"{where}: expected a list of {{'x','y','z'}} positions") from None
    if grid_xyz.ndim != 2 or len(grid_xyz) == 0:
        raise DitaevalError(f"{where}: the grid is empty")
    if not np.isfinite(grid_xyz).all():
        point = grid_xyz[~np.isfinite(grid_xyz).all(axis=1)][0].tolist()
        raise DitaevalError(f"{where}: position {point} is not finite (NaN or infinite)")
    grid_index = {(round(float(x), 2), round(float(z), 2)): i for i, (x, _, z) in enumerate(grid_xyz)}
    state_grid = np.empty(len(state_keys), dtype=np.int32)
    for sid, (x, z, _, _) in enumerate(coords):
        index = grid_index.get((round(x, 2), round(z, 2)))
        if index is None:
            raise DitaevalError(f"{where}: state {state_keys[sid]} stands on no grid point")
        state_grid[sid] = index
    return grid_xyz, state_grid


def _visibility(visible_doc, key_to_id: dict[str, int],
                where: Path) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
    """object_ids (sorted), instance_class int16 [I], instance_xyz float32 [I, 3] (metres), visible bool [S, I]."""
    if not isinstance(visible_doc, dict):
        raise DitaevalError(f"{where}: expected an object mapping objectId -> list of state keys")
    object_ids = tuple(sorted(visible_doc))
    instance_class = np.full(len(object_ids), -1, dtype=np.int16)
    instance_xyz = np.zeros((len(object_ids), 3), dtype=np.float32)
    visible = np.zeros((len(key_to_id), len(object_ids)), dtype=bool)
    for index, object_id in enumerate(object_ids):
        object_type, position = parse_object_id(object_id, str(where))
        instance_class[index] = CLASS_INDEX.get(object_type, -1)
        instance_xyz[index] = position
        keys = visible_doc[object_id]
        if not isinstance(keys, list):
            raise DitaevalError(f"{where}: {object_id} must map to a list of state keys")
        for key in keys:
            sid = key_to_id.get(key) if isinstance(key, str) else None
            if sid is None:
                raise DitaevalError(f"{where}: {object_id} is visible in {key!r}, a state not in graph.json")
            visible[sid, index] = True
    return object_ids, instance_class, instance_xyz, visible


def _boxes(boxes_doc, key_to_id: dict[str, int], where: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """box_offsets int64 [S + 1] (CSR by state), box_class int16 [B], box_xyxy int16 [B, 4] (pixels)."""
    if not isinstance(boxes_doc, dict):
        raise DitaevalError(f"{where}: expected an object mapping state key -> {{type: boxes}}")
    per_state: list[list[tuple[int, int, int, int, int]]] = [[] for _ in range(len(key_to_id))]
    for key, by_type in boxes_doc.items():
        sid = key_to_id.get(key)
        if sid is None:
            raise DitaevalError(f"{where}: state {key!r} is not in graph.json")
        per_state[sid].extend(_state_boxes(key, by_type, where))
    counts = np.array([len(b) for b in per_state], dtype=np.int64)
    box_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    flat_boxes = np.array([b for boxes in per_state for b in boxes], dtype=np.int16).reshape(-1, 5)
    return box_offsets, flat_boxes[:, 0].copy(), flat_boxes[:, 1:].copy()


def _state_boxes(key: str, by_type, where: Path) -> list[tuple[int, int, int, int, int]]:
    """The checked boxes of one state as (class, x1, y1, x2, y2) in pixels; unknown types dropped."""
    if not isinstance(by_type, dict):
        raise DitaevalError(f"{where}: state {key} must map to {{type: [x1,y1,x2,y2,...]}}")
    out = []
    for object_type, flat in by_type.items():
        if (not isinstance(flat, list) or len(flat) % 4 or not flat
                or not all(isinstance(v, int | float) and math.isfinite(v) for v in flat)):
            raise DitaevalError(
                f"{where}: {key} {object_type}: boxes must be a non-empty list of x1,y1,x2,y2 quadruples "
                f"of finite numbers")
        klass = CLASS_INDEX.get(object_type)
        for q in range(0, len(flat), 4):
            x1, y1, x2, y2 = (int(v) for v in flat[q:q + 4])
            if x2 < x1 or y2 < y1:
                raise DitaevalError(
                    f"{where}: {key} {object_type}: box {[x1, y1, x2, y2]} has x2 < x1 or y2 < y1")
            if min(x1, y1) < 0 or max(x2, y2) > FRAME_SIZE:
                raise DitaevalError(
                    f"{where}: {key} {object_type}: box {[x1, y1, x2, y2]} leaves the 300x300 frame")
            if klass is not None:
                out.append((klass, x1, y1, x2, y2))
    return out


def frame_array_path(array_dir: Path, scene: Scene, features_file: Path) -> Path:
    """Where ``FrameFeatures`` keeps a scene's rows as one array: named by the scene, its
    source hash and the feature file's size and modification time (hashing a large hdf5
    on every load would cost more than the array saves), so an edited file is re-read."""
    stat = features_file.stat()
    return (array_dir / f"{scene.folder.name}-{scene.source_hash[:20]}-frames-"
                        f"{stat.st_size}-{stat.st_mtime_ns}.npy")


def attach_frame_features(scene: Scene, array_dir: Path | None = None,
                          written: dict[str, tuple[list[str], np.ndarray]] | None = None) -> None:
    """Attach the scene folder's frame features, if it has any. With ``array_dir`` (the
    scene cache) their rows are kept there as one array (``FrameFeatures``) and a scene
    whose array is there already does not open the hdf5 at all.

    ``written``: what a builder has just written to the folder's feature files, {file name:
    (state keys, float32 [len(keys), dim] rows)}; those rows are kept as they are instead
    of being read back key by key.
    """
    if scene.folder is None:
        return
    for filename in FEATURE_FILES:
        path = scene.folder / filename
        if not path.is_file():
            continue
        array_path = None
        if array_dir is not None:
            array_path = frame_array_path(array_dir, scene, path)
            mapped = FrameFeatures.mapped(path, scene.state_keys, array_path)
            if mapped is not None:
                scene.frame_features = mapped
                return
        if written and filename in written:
            rows = _in_state_order(scene.state_keys, path, *written[filename])
            features = FrameFeatures.from_rows(path, scene.state_keys, rows, array_path)
        else:
            features = _read_features(scene.state_keys, path, array_path)
        features.close()
        scene.frame_features = features
        if array_path is not None:  # the arrays of older versions of this file
            for stale in array_dir.glob(f"{scene.folder.name}-*-frames-*.npy"):
                if stale != array_path:
                    stale.unlink(missing_ok=True)
        return


def _in_state_order(state_keys: tuple[str, ...], path: Path, keys: list[str], rows: np.ndarray) -> np.ndarray:
    """``rows`` (one per key of ``keys``) reordered to ``state_keys``."""
    row_of = {key: index for index, key in enumerate(keys)}
    _require_every_state(state_keys, path, row_of)
    return np.asarray(rows)[[row_of[k] for k in state_keys]]


def _require_every_state(state_keys: tuple[str, ...], path: Path, features) -> None:
    """One line naming the first state of ``state_keys`` that ``features`` (anything with
    ``in``: the keys of an hdf5 file or of the rows just written) lacks."""
    missing = [k for k in state_keys if k not in features]
    if missing:
        raise DitaevalError(f"{path}: no features for state {missing[0]} ({len(missing)} states missing)")


def _read_features(state_keys: tuple[str, ...], path: Path, array_path: Path | None) -> FrameFeatures:
    """The features of the hdf5 file ``path``, every row read and checked."""
    import h5py

    try:
        with h5py.File(path, "r") as handle:
            _require_every_state(state_keys, path, handle)
            dim = int(np.prod(handle[state_keys[0]].shape))
    except (OSError, AttributeError) as err:  # AttributeError: a group, not an array
        raise DitaevalError(f"{path}: not a readable hdf5 file ({err})") from None
    features = FrameFeatures(path, state_keys, dim, array_path)
    features.get([0])  # reads (and stores) every row: bad features are refused here
    return features
