"""Scene generator of the built-in world: layout -> navigation graph -> renders -> files.

A scene depends only on (world seed, scene name, GENERATOR_VERSION): its random draws come
from ``numpy.random.default_rng(SeedSequence([world_seed, crc32(name), attempt]))``; the
files are written with sorted keys and no timestamps, so the same seed gives
byte-identical files. A scene is built in a temporary folder beside its target and
renamed into place when complete; ``ensure_scene`` does nothing when the folder holds a
complete scene.
"""

from __future__ import annotations

import json
import os
import shutil
import zlib
from pathlib import Path

import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.io import atomic_write_json, dumps_json
from ditaeval.world.builtin.layout import (
    WALL_HEIGHT,
    WALL_THICKNESS,
    Layout,
    Navigation,
    generate_layout,
)
from ditaeval.world.builtin.render import (
    CAMERA_HEIGHT,
    FOV_DEG,
    FRAME_PIXELS,
    VISIBILITY_DISTANCE,
    PointRenderer,
    SceneMesh,
    frame_features,
)
from ditaeval.world.classes import ROOM_OFFSET, ROOM_TARGETS, ROOMS, room_of
from ditaeval.world.scene import FRAME_SIZE, GRID_STEP, HORIZONS, ROTATIONS, state_key

GENERATOR_VERSION = 3
BUILTIN_SCENES = tuple(f"FloorPlan{ROOM_OFFSET[room] + k}" for room in ROOMS for k in range(1, 36))
COMPLETE_MARKER = "builtin.json"  # written last: the folder holds a complete scene
AGENT_Y = 0.9  # grid.json y of the agent (its camera is CAMERA_HEIGHT above the floor)
MIN_TARGETS = 4
MAX_ATTEMPTS = 12
HEADINGS = {(0, 1): 0, (1, 1): 45, (1, 0): 90, (1, -1): 135, (0, -1): 180, (-1, -1): 225,
            (-1, 0): 270, (-1, 1): 315}
PALETTE = {  # wall, floor, ceiling colours drawn per scene
    "wall": ((230, 225, 210), (210, 220, 230), (235, 215, 200), (200, 210, 190), (240, 240, 235)),
    "floor": ((150, 110, 75), (180, 170, 160), (120, 100, 90), (200, 190, 170), (110, 120, 130)),
}


def scene_rng(world_seed: int, name: str, attempt: int) -> np.random.Generator:
    entropy = [int(world_seed) & 0xFFFFFFFF, zlib.crc32(name.encode("utf-8")), int(attempt)]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def _targets_in_reach(layout: Layout, points: np.ndarray) -> list[str]:
    """Room targets with an instance within the visibility distance of a reachable point."""
    out = []
    for target in ROOM_TARGETS[layout.room]:
        for instance in layout.instances:
            if instance.type != target:
                continue
            dx = np.maximum(np.maximum(instance.low[0] - points[:, 0], points[:, 0] - instance.high[0]), 0)
            dz = np.maximum(np.maximum(instance.low[2] - points[:, 1], points[:, 1] - instance.high[2]), 0)
            if (np.hypot(dx, dz) <= VISIBILITY_DISTANCE - 0.25).any():
                out.append(target)
                break
    return out


def build_scene(name: str, world_seed: int) -> dict:
    """Generate one scene in memory: the offline files' contents plus frames and features."""
    if name not in BUILTIN_SCENES:
        raise DitaevalError(f"unknown built-in scene {name!r}: use FloorPlan1-35, 201-235, 301-335 or 401-435")
    room = room_of(name)
    for attempt in range(MAX_ATTEMPTS):
        rng = scene_rng(world_seed, name, attempt)
        layout = generate_layout(room, rng)
        points, links = Navigation(layout).reachable_points()
        if len(points) < 20 or len(_targets_in_reach(layout, points)) < MIN_TARGETS:
            continue
        scene = render_scene(name, layout, points, links, rng)
        if len(scene["targets_visible"]) >= MIN_TARGETS:
            return scene
    raise DitaevalError(f"{name}: no layout with {MIN_TARGETS} reachable targets in {MAX_ATTEMPTS} attempts "
                        f"(world seed {world_seed}); try another --world-seed")


def render_scene(name: str, layout: Layout, points: np.ndarray, links, rng: np.random.Generator) -> dict:
    """Render every state of a layout: the offline files' contents plus frames and features."""
    palette = [PALETTE["wall"][int(rng.integers(5))], PALETTE["floor"][int(rng.integers(5))], (245, 245, 245)]
    mesh = SceneMesh(layout, *palette)
    # The renderer copies the instance boxes now, so the id nudge below moves no rendered box.
    renderer = PointRenderer(layout, mesh)
    object_ids = _unique_object_ids(layout.instances)
    types = [i.type for i in layout.instances]
    boxes_doc, visible_doc, frames = _render_states(renderer, points, types, object_ids)
    keys = sorted(boxes_doc)
    targets_visible = sorted({types[object_ids.index(oid)] for oid, ks in visible_doc.items() if ks}
                             & set(ROOM_TARGETS[layout.room]))
    frame_stack = np.stack([frames[k] for k in keys])
    features = frame_features(frame_stack)
    return {"graph": _graph_doc(points, links, keys), "grid": _grid_doc(points), "visible": visible_doc,
            "boxes": {k: boxes_doc[k] for k in keys}, "geometry": _geometry_doc(name, layout, object_ids),
            "keys": keys, "frames": frame_stack, "features": features, "targets_visible": targets_visible}


def _unique_object_ids(instances: list) -> list[str]:
    """The instances' objectIds, made unique by raising (0.01 m steps) an instance whose id is taken."""
    object_ids = [i.object_id() for i in instances]
    if len(set(object_ids)) != len(object_ids):  # two instances rounding to one id: nudge
        seen: dict[str, int] = {}
        for index in range(len(object_ids)):
            while object_ids[index] in seen:
                instances[index].center[1] += 0.01
                object_ids[index] = instances[index].object_id()
            seen[object_ids[index]] = index
    return object_ids


def _render_states(renderer: PointRenderer, points: np.ndarray, types: list[str], object_ids: list[str]):
    """(objects_bb: key -> {type: flat boxes}, visible_object_map: objectId -> sorted keys,
    frames: key -> uint8 [FRAME_PIXELS, FRAME_PIXELS, 3]) of every state on the points [G, 2]."""
    views = [(r, h) for r in ROTATIONS for h in HORIZONS]  # render.view_lookup order
    boxes_doc: dict[str, dict[str, list[int]]] = {}
    visible_doc: dict[str, list[str]] = {oid: [] for oid in object_ids}
    frames: dict[str, np.ndarray] = {}
    for x, z in points.tolist():
        boxes, frame_views, distance = renderer.render_point(x, z)
        near = (distance <= VISIBILITY_DISTANCE).tolist()
        box_lists = boxes.tolist()
        detected_views = boxes[:, :, 0] >= 0
        for v, (rotation, horizon) in enumerate(views):
            key = state_key(x, z, rotation, horizon)
            by_type: dict[str, list[int]] = {}
            for index in np.flatnonzero(detected_views[v]).tolist():
                by_type.setdefault(types[index], []).extend(box_lists[v][index])
                if near[index]:
                    visible_doc[object_ids[index]].append(key)
            boxes_doc[key] = by_type
            frames[key] = frame_views[v]
    for oid in visible_doc:
        visible_doc[oid].sort()
    return boxes_doc, visible_doc, frames


def _graph_doc(points: np.ndarray, links, keys: list[str]) -> dict:
    """graph.json: node-link graph over the state keys, with every move the links [(a, b)] of
    the points [G, 2] allow, plus both rotations and the look up/down of every state."""
    point_index = {(round(x, 2), round(z, 2)): g for g, (x, z) in enumerate(points.tolist())}
    heading_links = {}
    for a, b in links:
        step = np.round((points[b] - points[a]) / GRID_STEP).astype(int)
        heading_links[(a, HEADINGS[(int(step[0]), int(step[1]))])] = b
    edges = []
    for x, z in points.tolist():
        g = point_index[(round(x, 2), round(z, 2))]
        for rotation in ROTATIONS:
            for horizon in HORIZONS:
                key = state_key(x, z, rotation, horizon)
                target = heading_links.get((g, rotation))
                if target is not None:
                    edges.append((key, state_key(*points[target], rotation, horizon)))
                edges.append((key, state_key(x, z, (rotation - 45) % 360, horizon)))
                edges.append((key, state_key(x, z, (rotation + 45) % 360, horizon)))
                edges.append((key, state_key(x, z, rotation, 30 - horizon)))
    edges.sort()
    return {"directed": True, "multigraph": False, "graph": {},
            "nodes": [{"id": k} for k in keys],
            "links": [{"source": s, "target": t} for s, t in edges]}


def _grid_doc(points: np.ndarray) -> list[dict]:
    """grid.json: one {x, y, z} position (metres) per point of points [G, 2]."""
    return [{"x": round(float(x), 2), "y": AGENT_Y, "z": round(float(z), 2)} for x, z in points.tolist()]


def _geometry_doc(name: str, layout: Layout, object_ids: list[str]) -> dict:
    """geometry.json: what the viewer draws (see docs/ARCHITECTURE.md), metres."""
    return {
        "scene": name, "room": layout.room,
        "outline": [[float(x), float(z)] for x, z in layout.outline],
        "wall_height": WALL_HEIGHT,
        "walls": [{"start": [float(a[0]), float(a[1])], "end": [float(b[0]), float(b[1])],
                   "thickness": WALL_THICKNESS} for a, b in layout.walls],
        "instances": [{"object_id": oid, "type": inst.type,
                       "center": [round(float(c), 4) for c in inst.center],
                       "size": [round(float(s), 4) for s in inst.size], "yaw_deg": float(inst.yaw),
                       "color": [int(c) for c in inst.color]}
                      for oid, inst in zip(object_ids, layout.instances, strict=True)],
        "camera": {"fov_deg": FOV_DEG, "height_m": CAMERA_HEIGHT, "frame_size": FRAME_SIZE,
                   "frame_pixels": FRAME_PIXELS},
    }


def _compact_json(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode("utf-8")


def _write_hdf5(path: Path, keys: list[str], arrays: np.ndarray, deflate: int) -> None:
    """One dataset per state key (h5py's low-level API: several times faster than
    ``create_dataset`` for thousands of small datasets); no timestamps, so the bytes
    depend on the data only."""
    import h5py

    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_libver_bounds(h5py.h5f.LIBVER_EARLIEST, h5py.h5f.LIBVER_LATEST)
    fid = h5py.h5f.create(str(path).encode(), h5py.h5f.ACC_TRUNC, fapl=fapl)
    try:
        shape = arrays.shape[1:]
        space = h5py.h5s.create_simple(shape)
        dtype = h5py.h5t.py_create(arrays.dtype)
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_obj_track_times(False)
        if deflate:
            dcpl.set_chunk(shape)
            dcpl.set_deflate(deflate)
        for key, array in zip(keys, arrays, strict=True):
            dataset = h5py.h5d.create(fid, key.encode(), dtype, space, dcpl=dcpl)
            dataset.write(h5py.h5s.ALL, h5py.h5s.ALL, np.ascontiguousarray(array))
    finally:
        fid.close()


def write_scene(scene: dict, folder: Path, world_seed: int) -> None:
    """Write a built scene into ``folder`` (created; must not exist)."""
    folder.mkdir(parents=True)
    (folder / "graph.json").write_bytes(_compact_json(scene["graph"]))
    (folder / "grid.json").write_bytes(_compact_json(scene["grid"]))
    (folder / "visible_object_map.json").write_bytes(_compact_json(scene["visible"]))
    (folder / "objects_bb.json").write_bytes(_compact_json(scene["boxes"]))
    (folder / "geometry.json").write_text(dumps_json(scene["geometry"]), encoding="utf-8")
    _write_hdf5(folder / "frames.hdf5", scene["keys"], scene["frames"], deflate=1)
    for filename, (keys, rows) in written_features(scene).items():
        _write_hdf5(folder / filename, keys, rows, deflate=0)
    atomic_write_json(folder / COMPLETE_MARKER, {"generator_version": GENERATOR_VERSION,
                                                 "world_seed": int(world_seed),
                                                 "scene": scene["geometry"]["scene"]})


def written_features(scene: dict) -> dict[str, tuple[list[str], np.ndarray]]:
    """The feature rows ``write_scene`` writes, by file name (``attach_frame_features``'s
    ``written``): a scene loaded right after it is built is not read back key by key."""
    return {"frame_features.hdf5": (scene["keys"], scene["features"])}


def is_complete(folder: Path) -> bool:
    return (Path(folder) / COMPLETE_MARKER).is_file()


def ensure_scene(name: str, world_seed: int, folder) -> Path:
    """Generate scene ``name`` into ``folder`` unless a complete copy is there already."""
    build_into(name, world_seed, folder)
    return Path(folder)


def build_into(name: str, world_seed: int, folder) -> dict | None:
    """``ensure_scene``, returning the scene it built (``build_scene``'s dict), or None when
    ``folder`` was complete already or another process completed it first."""
    folder = Path(folder)
    if is_complete(folder):
        return None
    scene = build_scene(name, world_seed)
    folder.parent.mkdir(parents=True, exist_ok=True)
    temporary = folder.parent / f".{folder.name}.building-{os.getpid()}"
    if temporary.exists():
        shutil.rmtree(temporary)
    try:
        write_scene(scene, temporary, world_seed)
        if folder.exists():  # an incomplete earlier attempt
            if is_complete(folder):
                shutil.rmtree(temporary)
                return None
            shutil.rmtree(folder)
        os.replace(temporary, folder)
    except FileExistsError:  # another process finished the same scene first
        shutil.rmtree(temporary, ignore_errors=True)
        return None
    except OSError as err:
        shutil.rmtree(temporary, ignore_errors=True)
        if is_complete(folder):
            return None
        raise DitaevalError(f"{folder}: cannot write the built-in scene ({err}); check the cache folder") from None
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    return scene
