"""Scene generator of the built-in world (being written: see issue 3)."""

from ditaeval.world.classes import ROOM_OFFSET, ROOMS

GENERATOR_VERSION = 1
BUILTIN_SCENES = tuple(f"FloorPlan{ROOM_OFFSET[room] + k}" for room in ROOMS for k in range(1, 36))


def ensure_scene(name, world_seed, folder):
    raise NotImplementedError("the built-in world generator is not written yet")
