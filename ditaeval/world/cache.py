"""Binary cache of parsed scenes.

One ``.npz`` per scene (``np.load(allow_pickle=False)``: no code runs on load), named by
the scene and the content hash of its source JSON files, so edited data is re-parsed and
an unchanged scene loads in milliseconds, and beside it the scene's frame features as one
``.npy`` array, memory-mapped when read (``world/offline.py:frame_array_path``). Written
atomically. The cache folder is
``--cache-dir``, else ``$DITAEVAL_CACHE``, else the user's cache directory.
"""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path

import numpy as np

from ditaeval.io import atomic_write_bytes
from ditaeval.world.classes import NUM_CLASSES
from ditaeval.world.offline import attach_frame_features, parse_scene, source_hash
from ditaeval.world.scene import CONTENT_FIELDS, Scene

CACHE_FORMAT = 1
_ARRAYS = [name for name in CONTENT_FIELDS if name not in {"name", "room"}]  # name, room: in "meta"
_STRINGS = {"state_keys", "object_ids"}


def resolve_cache_dir(cache_dir: str | os.PathLike | None = None) -> Path:
    if cache_dir:
        path = Path(cache_dir)
    elif os.environ.get("DITAEVAL_CACHE"):
        path = Path(os.environ["DITAEVAL_CACHE"])
    else:
        import platformdirs

        path = Path(platformdirs.user_cache_dir("ditaeval"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def cache_path(cache_dir: Path, folder: Path, digest: str) -> Path:
    return cache_dir / "scenes" / f"{folder.name}-{digest[:20]}-v{CACHE_FORMAT}.npz"


def save_cached(scene: Scene, path: Path) -> None:
    arrays = {}
    for name in _ARRAYS:
        value = getattr(scene, name)
        arrays[name] = np.array(value, dtype=str) if name in _STRINGS else value
    arrays["meta"] = np.array([scene.name, scene.room, scene.source_hash])
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())
    for stale in path.parent.glob(f"{scene.name}-*.npz"):  # older versions of this scene
        if stale != path:
            stale.unlink(missing_ok=True)


def _consistent(scene: Scene) -> bool:
    """Whether the arrays have the shapes, dtypes and index ranges of ``Scene``'s docstring
    (a cache file edited or written by other code may not; the parser's always do)."""
    def length(array: np.ndarray) -> int:
        return array.shape[0] if array.ndim else -1

    states, instances = scene.num_states, scene.num_instances
    boxes, points = length(scene.box_class), length(scene.grid_xyz)
    expected = {
        "state_xz": (np.float32, (states, 2)), "state_rotation": (np.int16, (states,)),
        "state_horizon": (np.int16, (states,)), "state_grid": (np.int32, (states,)),
        "grid_xyz": (np.float32, (points, 3)), "next_state": (np.int32, (states, 6)),
        "instance_class": (np.int16, (instances,)), "instance_xyz": (np.float32, (instances, 3)),
        "visible": (np.bool_, (states, instances)), "box_offsets": (np.int64, (states + 1,)),
        "box_class": (np.int16, (boxes,)), "box_xyxy": (np.int16, (boxes, 4)),
    }
    if any(getattr(scene, name).dtype != dtype or getattr(scene, name).shape != shape
           for name, (dtype, shape) in expected.items()):
        return False
    offsets = scene.box_offsets
    return bool(states and offsets[0] == 0 and offsets[-1] == boxes and (np.diff(offsets) >= 0).all()
                and ((scene.next_state >= 0) & (scene.next_state < states)).all()
                and ((scene.state_grid >= 0) & (scene.state_grid < points)).all()
                and ((scene.box_class >= 0) & (scene.box_class < NUM_CLASSES)).all()
                and ((scene.instance_class >= -1) & (scene.instance_class < NUM_CLASSES)).all()
                and np.isfinite(scene.grid_xyz).all() and np.isfinite(scene.state_xz).all())


def load_cached(path: Path, folder: Path) -> Scene | None:
    """The cached scene, or None when the cache file is missing, unreadable or inconsistent
    (the caller parses the scene again and rewrites it)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            values = {name: data[name] for name in _ARRAYS}
            name, room, digest = (str(v) for v in data["meta"])
        for name_ in _STRINGS:
            values[name_] = tuple(str(v) for v in values[name_].reshape(-1).tolist())
    except (OSError, KeyError, ValueError, TypeError, zipfile.BadZipFile, EOFError):
        return None
    scene = Scene(name=name, room=room, folder=folder, source_hash=digest, **values)
    if not _consistent(scene):
        return None
    attach_frame_features(scene, path.parent)
    return scene


def load_scene(folder: str | os.PathLike, cache_dir: str | os.PathLike | None = None,
               written: dict[str, tuple[list[str], np.ndarray]] | None = None) -> Scene:
    """Load a scene folder through the cache (parse and store on a miss; ``written``: the
    feature rows a builder has just written to the folder, see ``attach_frame_features``)."""
    folder = Path(folder)
    if not folder.is_dir():
        from ditaeval.errors import DitaevalError

        raise DitaevalError(f"{folder}: no such scene folder")
    digest = source_hash(folder)
    path = cache_path(resolve_cache_dir(cache_dir), folder, digest)
    scene = load_cached(path, folder) if path.is_file() else None
    if scene is None or scene.source_hash != digest:
        scene = parse_scene(folder, array_dir=path.parent, written=written)
        save_cached(scene, path)
    return scene
