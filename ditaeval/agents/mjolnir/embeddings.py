"""Class embeddings: the committed sentence vectors, or GloVe from a real download.

- Default: ``ditaeval/data/class_embeddings.npy``, float32 [101, 384], one
  all-MiniLM-L6-v2 sentence vector per class name, made by
  ``scripts/make_class_embeddings.py`` (the model is not needed at run time).
- A real offline download with ``thor_glove/glove_thorv1_300.hdf5`` (object type ->
  300-d GloVe vector, ``World.global_files.glove``): those vectors, [101, 300].

The width E is whatever the source gives; networks take it from the array.
"""

from __future__ import annotations

import io
from importlib import resources
from pathlib import Path

import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.io import sha256_bytes
from ditaeval.world.classes import CLASSES

ASSET = "class_embeddings.npy"


def builtin_embeddings() -> np.ndarray:
    """float32 [N, E] committed class vectors (row = class index)."""
    data = resources.files("ditaeval.data").joinpath(ASSET).read_bytes()
    vectors = np.load(io.BytesIO(data), allow_pickle=False)
    if vectors.shape[0] != len(CLASSES):
        raise DitaevalError(f"{ASSET} has {vectors.shape[0]} rows for {len(CLASSES)} classes; "
                            f"rerun scripts/make_class_embeddings.py")
    return np.ascontiguousarray(vectors, dtype=np.float32)


def glove_embeddings(path: str | Path) -> np.ndarray:
    """float32 [N, 300] from ``glove_thorv1_300.hdf5`` (one dataset per object type)."""
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as handle:
            missing = [name for name in CLASSES if name not in handle]
            if missing:
                raise DitaevalError(f"{path}: no vector for class {missing[0]} "
                                    f"({len(missing)} missing); is this glove_thorv1_300.hdf5?")
            rows = [np.asarray(handle[name], dtype=np.float32).reshape(-1) for name in CLASSES]
    except OSError as err:
        raise DitaevalError(f"{path}: not a readable hdf5 file ({err})") from None
    return np.ascontiguousarray(np.stack(rows))


def class_embeddings(glove_path: str | Path | None = None) -> np.ndarray:
    """The embeddings a model uses: GloVe when a download provides it, else the built-in."""
    return glove_embeddings(glove_path) if glove_path is not None else builtin_embeddings()


def world_embeddings(world) -> np.ndarray:
    """``class_embeddings`` for a ``World`` (GloVe of a real download when present)."""
    return class_embeddings(world.global_files.glove)


def embedding_hash(embeddings: np.ndarray) -> str:
    """sha256 of the float32 bytes and shape: identifies the vectors a model was built on."""
    array = np.ascontiguousarray(embeddings, dtype=np.float32)
    return sha256_bytes(repr(array.shape).encode() + array.tobytes())


def class_list_hash(classes: tuple[str, ...] = CLASSES) -> str:
    """sha256 of the class names in order."""
    return sha256_bytes("\n".join(classes).encode())
