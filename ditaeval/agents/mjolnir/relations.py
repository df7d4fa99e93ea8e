"""The relation prior: the class adjacency of the GCN and the child-to-parent table.

Either loaded from a real download (``gcn/adjmat.dat``, ``c2p_prob.json``) or computed
from the *training* scenes by co-occurrence of detections (objects_bb):

- counts over all states of all given scenes: n_i = states where class i is detected,
  n_ij = states where i and j are both detected;
- ``adjacency[i, j] = 1`` when n_ij >= ``min_count`` and n_ij / max(n_i, n_j) >=
  ``min_share`` (the pair is seen together in at least that share of the states where
  the more frequent of the two is seen); the diagonal is 1 (every class keeps its own
  features through the GCN);
- ``c2p[room][child][parent] = n_ij / n_i`` = P(parent detected | child detected) over
  the states of that room's training scenes, for the room's targets as children, keeping
  the ``top_parents`` likeliest parents (other than the child) with probability > 0.

Both go into a checkpoint (``to_metadata`` + the adjacency tensor), so evaluation uses
the prior training used.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX, CLASSES, NUM_CLASSES, ROOM_TARGETS
from ditaeval.world.scene import Scene

DEFAULT_MIN_SHARE = 0.1
DEFAULT_MIN_COUNT = 5
DEFAULT_TOP_PARENTS = 3


@dataclass
class RelationPrior:
    """adjacency: float32 [N, N] (binary); c2p: {room: {child: {parent: probability}}}."""

    adjacency: np.ndarray
    c2p: dict[str, dict[str, dict[str, float]]]
    source: dict = field(default_factory=dict)  # how it was made (rule and inputs)

    def to_metadata(self) -> dict:
        """JSON-ready description (the adjacency travels as a tensor beside it)."""
        return {"source": self.source, "c2p": self.c2p,
                "adjacency_edges": int(np.count_nonzero(self.adjacency))}

    @classmethod
    def from_metadata(cls, metadata: dict, adjacency: np.ndarray) -> RelationPrior:
        return cls(adjacency=np.asarray(adjacency, dtype=np.float32), c2p=metadata["c2p"],
                   source=metadata.get("source", {}))

    @classmethod
    def from_scenes(cls, scenes: list[Scene], min_share: float = DEFAULT_MIN_SHARE,
                    min_count: int = DEFAULT_MIN_COUNT,
                    top_parents: int = DEFAULT_TOP_PARENTS) -> RelationPrior:
        """The co-occurrence rule of the module docstring over the given (training) scenes."""
        if not scenes:
            raise DitaevalError("no training scenes to compute the relation prior from")
        totals = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)
        per_room: dict[str, np.ndarray] = {}
        for scene in scenes:
            detected = scene.detected.astype(np.float32)
            joint = np.rint(detected.T @ detected).astype(np.int64)  # diagonal = n_i
            totals += joint
            per_room[scene.room] = per_room.get(scene.room, 0) + joint
        counts = np.diag(totals)
        larger = np.maximum.outer(counts, counts)
        adjacency = (totals >= min_count) & (totals >= min_share * larger) & (larger > 0)
        np.fill_diagonal(adjacency, True)
        c2p: dict[str, dict[str, dict[str, float]]] = {}
        for room, joint in sorted(per_room.items()):
            c2p[room] = {}
            for child in ROOM_TARGETS.get(room, ()):
                i = CLASS_INDEX[child]
                if joint[i, i] == 0:
                    continue
                probs = joint[i] / joint[i, i]
                probs[i] = 0.0
                order = [j for j in np.argsort(-probs, kind="stable")[:top_parents] if probs[j] > 0]
                c2p[room][child] = {CLASSES[j]: round(float(probs[j]), 6) for j in order}
        source = {"kind": "co-occurrence", "scenes": sorted(s.name for s in scenes),
                  "min_share": min_share, "min_count": min_count, "top_parents": top_parents}
        return cls(adjacency=adjacency.astype(np.float32), c2p=c2p, source=source)

    @classmethod
    def from_files(cls, adjacency_path: str | Path, c2p_path: str | Path | None = None
                   ) -> RelationPrior:
        """The original's files: ``gcn/adjmat.dat`` (torch-saved [N, N]) and ``c2p_prob.json``."""
        import pickle

        import torch

        adjacency_path = Path(adjacency_path)
        try:
            loaded = torch.load(adjacency_path, map_location="cpu", weights_only=True)
        except (pickle.UnpicklingError, RuntimeError, EOFError, OSError) as err:
            raise DitaevalError(f"{adjacency_path}: not a torch-saved matrix loadable without "
                                f"running code ({str(err).splitlines()[0][:120]})") from None
        matrix = loaded.numpy() if isinstance(loaded, torch.Tensor) else np.asarray(loaded)
        if matrix.shape != (NUM_CLASSES, NUM_CLASSES):
            raise DitaevalError(f"{adjacency_path}: adjacency has shape {matrix.shape}, expected "
                                f"{(NUM_CLASSES, NUM_CLASSES)}")
        c2p = cls.from_files_c2p(c2p_path) if c2p_path is not None else {}
        source = {"kind": "files", "adjacency": str(adjacency_path),
                  "c2p": str(c2p_path) if c2p_path else None}
        return cls(adjacency=matrix.astype(np.float32), c2p=c2p, source=source)

    @classmethod
    def for_world(cls, world, train_scene_names: list[str]) -> RelationPrior:
        """The download's files where present; what is missing comes from the training scenes."""
        files = world.global_files
        if files.adjacency is not None and files.c2p is not None:
            return cls.from_files(files.adjacency, files.c2p)
        computed = cls.from_scenes([world.load(name) for name in train_scene_names])
        if files.adjacency is None and files.c2p is None:
            return computed
        if files.adjacency is not None:
            loaded = cls.from_files(files.adjacency)
            return cls(adjacency=loaded.adjacency, c2p=computed.c2p,
                       source={"kind": "mixed", "adjacency": loaded.source, "c2p": computed.source})
        loaded_c2p = cls.from_files_c2p(files.c2p)
        return cls(adjacency=computed.adjacency, c2p=loaded_c2p,
                   source={"kind": "mixed", "adjacency": computed.source, "c2p": str(files.c2p)})

    @staticmethod
    def from_files_c2p(path: str | Path) -> dict:
        """``c2p_prob.json``: {room: {child: {parent: probability}}}."""
        try:
            return json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise DitaevalError(f"{path}: not a readable c2p_prob.json ({err})") from None
