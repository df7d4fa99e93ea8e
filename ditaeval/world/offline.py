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


def parse_scene(folder: str | Path, name: str | None = None) -> Scene:
    """Read and validate one scene folder. ``name`` defaults to the folder's name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DitaevalError(f"{folder}: no such scene folder")
    name = name or folder.name
    room = room_of(name)
    graph_doc, graph_raw = _load_json(folder, "graph.json")
    grid_doc, grid_raw = _load_json(folder, "grid.json")
    visible_doc, visible_raw = _load_json(folder, "visible_object_map.json")
    boxes_doc, boxes_raw = _load_json(folder, "objects_bb.json")
    digest = sha256_bytes(
        "\n".join(
            f"{n}:{sha256_bytes(r)}"
            for n, r in zip(REQUIRED_FILES, (graph_raw, grid_raw, visible_raw, boxes_raw), strict=True)
        ).encode()
    )

    # --- graph.json: networkx node-link ---------------------------------------------------
    where = folder / "graph.json"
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
    if not node_keys:
        raise DitaevalError(f"{where}: the graph has no states")
    parsed = {key: parse_key(key, str(where)) for key in node_keys}
    if len(parsed) != len(node_keys):
        raise DitaevalError(f"{where}: a state appears twice among the nodes")
    # Canonical state order: by position, then rotation, then horizon.
    state_keys = tuple(sorted(parsed, key=lambda k: parsed[k]))
    key_to_id = {key: index for index, key in enumerate(state_keys)}
    coords = np.array([parsed[k] for k in state_keys], dtype=np.float64)
    for key in state_keys:  # keys must be in canonical format so lookups by rule match
        x, z, rotation, horizon = parsed[key]
        if state_key(x, z, rotation, horizon) != key:
            raise DitaevalError(f"{where}: state key {key!r} is not in the format x.xx|z.zz|rot|hor")

    edges = set()
    for source, target in edge_keys:
        if source not in key_to_id or target not in key_to_id:
            raise DitaevalError(f"{where}: link {source!r} -> {target!r} names a state that is not a node")
        edges.add((key_to_id[source], key_to_id[target]))

    # Transition table from the move rules, checked against the graph's edges.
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

    # --- grid.json -------------------------------------------------------------------------
    where = folder / "grid.json"
    try:
        grid_xyz = np.array([[p["x"], p["y"], p["z"]] for p in grid_doc], dtype=np.float32)
    except (TypeError, KeyError, ValueError):
        raise DitaevalError(f"{where}: expected a list of {{'x','y','z'}} positions") from None
    if grid_xyz.ndim != 2 or len(grid_xyz) == 0:
        raise DitaevalError(f"{where}: the grid is empty")
    grid_index = {(round(float(x), 2), round(float(z), 2)): i for i, (x, _, z) in enumerate(grid_xyz)}
    state_grid = np.empty(num_states, dtype=np.int32)
    for sid, (x, z, _, _) in enumerate(coords):
        index = grid_index.get((round(x, 2), round(z, 2)))
        if index is None:
            raise DitaevalError(f"{where}: state {state_keys[sid]} stands on no grid point")
        state_grid[sid] = index

    # --- visible_object_map.json -------------------------------------------------------------
    where = folder / "visible_object_map.json"
    if not isinstance(visible_doc, dict):
        raise DitaevalError(f"{where}: expected an object mapping objectId -> list of state keys")
    object_ids = tuple(sorted(visible_doc))
    instance_class = np.full(len(object_ids), -1, dtype=np.int16)
    instance_xyz = np.zeros((len(object_ids), 3), dtype=np.float32)
    visible = np.zeros((num_states, len(object_ids)), dtype=bool)
    for index, object_id in enumerate(object_ids):
        object_type, position = parse_object_id(object_id, str(where))
        instance_class[index] = CLASS_INDEX.get(object_type, -1)
        instance_xyz[index] = position
        keys = visible_doc[object_id]
        if not isinstance(keys, list):
            raise DitaevalError(f"{where}: {object_id} must map to a list of state keys")
        for key in keys:
            sid = key_to_id.get(key)
            if sid is None:
                raise DitaevalError(f"{where}: {object_id} is visible in {key!r}, a state not in graph.json")
            visible[sid, index] = True

    # --- objects_bb.json ---------------------------------------------------------------------
    where = folder / "objects_bb.json"
    if not isinstance(boxes_doc, dict):
        raise DitaevalError(f"{where}: expected an object mapping state key -> {{type: boxes}}")
    per_state: list[list[tuple[int, int, int, int, int]]] = [[] for _ in range(num_states)]
    for key, by_type in boxes_doc.items():
        sid = key_to_id.get(key)
        if sid is None:
            raise DitaevalError(f"{where}: state {key!r} is not in graph.json")
        if not isinstance(by_type, dict):
            raise DitaevalError(f"{where}: state {key} must map to {{type: [x1,y1,x2,y2,...]}}")
        for object_type, flat in by_type.items():
            if (not isinstance(flat, list) or len(flat) % 4 or not flat
                    or not all(isinstance(v, int | float) for v in flat)):
                raise DitaevalError(
                    f"{where}: {key} {object_type}: boxes must be a non-empty list of x1,y1,x2,y2 quadruples")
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
                    per_state[sid].append((klass, x1, y1, x2, y2))
    counts = np.array([len(b) for b in per_state], dtype=np.int64)
    box_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    flat_boxes = np.array([b for boxes in per_state for b in boxes], dtype=np.int16).reshape(-1, 5)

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
        box_class=flat_boxes[:, 0].copy(),
        box_xyxy=flat_boxes[:, 1:].copy(),
        folder=folder,
        source_hash=digest,
    )
    attach_frame_features(scene)
    return scene


def attach_frame_features(scene: Scene) -> None:
    """Attach the scene folder's frame features, if it has any (read lazily)."""
    if scene.folder is None:
        return
    for filename in FEATURE_FILES:
        path = scene.folder / filename
        if path.is_file():
            import h5py

            try:
                with h5py.File(path, "r") as handle:
                    missing = [k for k in scene.state_keys if k not in handle]
                    if missing:
                        raise DitaevalError(
                            f"{path}: no features for state {missing[0]} ({len(missing)} states missing)")
                    dim = int(np.prod(handle[scene.state_keys[0]].shape))
            except OSError as err:
                raise DitaevalError(f"{path}: not a readable hdf5 file ({err})") from None
            scene.frame_features = FrameFeatures(path, scene.state_keys, dim)
            return
