"""``ditaeval checkpoints import``: an original ``.dat`` of any family as a ditaeval checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ditaeval.agents.baselines import BASELINE_AGENTS
from ditaeval.agents.checkpoints import read_original_state_dict
from ditaeval.agents.judge.checkpoint import judge_from_original, save_judge
from ditaeval.agents.mjolnir.checkpoint import policy_from_original, save_policy
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.errors import DitaevalError
from ditaeval.io import sha256_file

BASELINE_IMPORT_KINDS = BASELINE_AGENTS  # baselines/checkpoint.py imports them
IMPORT_KINDS = ("mjolnir-o", "judge") + BASELINE_IMPORT_KINDS


def import_original(kind: str, source: str | Path, out: str | Path, box_rule: str | None = None,
                    embeddings: np.ndarray | None = None, c2p: dict | None = None) -> dict:
    """Convert an original ``.dat`` (``mjolnir-o``, ``judge`` or a baseline of
    ``BASELINE_IMPORT_KINDS``, see ``baselines/checkpoint.import_baseline``) into a ditaeval
    checkpoint.

    The policy keeps its own embeddings (``all_glove``); its recorded adjacency is the
    non-zero pattern of the imported (normalised, trained) ``A``. A judge records the
    class ``embeddings`` its inputs use (default: the built-in ones). Box rule defaults:
    ``mean`` for MJOLNIR-o (how it was trained), ``largest`` for the judge.
    """
    from ditaeval.agents.mjolnir.embeddings import builtin_embeddings

    if kind not in IMPORT_KINDS:
        raise DitaevalError(f"unknown import kind {kind!r}: use one of {', '.join(IMPORT_KINDS)}")
    if kind in BASELINE_IMPORT_KINDS:
        from ditaeval.agents.baselines.checkpoint import import_baseline

        vectors = builtin_embeddings() if embeddings is None else embeddings
        return import_baseline(kind, source, out, vectors, box_rule=box_rule, c2p=c2p)
    state = read_original_state_dict(source)
    provenance = {"imported_from": {"file": Path(source).name, "sha256": sha256_file(source),
                                    "kind": kind}}
    if kind == "mjolnir-o":
        model = policy_from_original(state, source)
        adjacency = (model.A.detach().numpy() != 0).astype(np.float32)
        prior = RelationPrior(adjacency=adjacency, c2p=c2p or {},
                              source={"kind": "imported", "file": Path(source).name})
        return save_policy(out, model, box_rule or "mean", prior, provenance)
    model = judge_from_original(state, source)
    vectors = builtin_embeddings() if embeddings is None else np.asarray(embeddings, np.float32)
    if vectors.shape[1] != model.config.embed_dim:
        raise DitaevalError(f"{source}: the judge takes {model.config.embed_dim}-wide class embeddings, "
                            f"the given ones are {vectors.shape[1]} wide; pass the GloVe file "
                            f"(--glove thor_glove/glove_thorv1_300.hdf5)")
    return save_judge(out, model, vectors, box_rule or "largest", provenance)
