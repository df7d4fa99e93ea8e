"""The built-in THOR-like world: 140 procedurally generated scenes in the offline format.

Contract used by ``ditaeval.world.source.World``:

- ``GENERATOR_VERSION``: bumped whenever generated files would change.
- ``BUILTIN_SCENES``: the 140 scene names (FloorPlan1-35, 201-235, 301-335, 401-435).
- ``ensure_scene(name, world_seed, folder)``: generate the scene into ``folder`` unless a
  complete copy is already there (atomically: a half-built folder is never used);
  ``build_into`` does the same and returns what it built, whose ``written_features`` a
  caller passes on to ``load_scene`` so the new files are not read back.
"""

from ditaeval.world.builtin.generate import (  # noqa: F401
    BUILTIN_SCENES,
    GENERATOR_VERSION,
    build_into,
    ensure_scene,
    written_features,
)
