"""Object classes, rooms, targets and scene splits (facts of AI2-THOR v1 and the paper).

The 101 classes and their order come from ``all_objects_v1.txt``; the class index is
the row of every N-sized array in ditaeval. Rooms use the original code's names.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

from ditaeval.errors import DitaevalError


def _data_text(name: str) -> str:
    return resources.files("ditaeval.data").joinpath(name).read_text(encoding="utf-8")


CLASSES: tuple[str, ...] = tuple(
    line.strip() for line in _data_text("all_objects_v1.txt").splitlines() if line.strip()
)
CLASS_INDEX: dict[str, int] = {name: index for index, name in enumerate(CLASSES)}
NUM_CLASSES = len(CLASSES)

ROOMS: tuple[str, ...] = ("Kitchen", "Living_Room", "Bedroom", "Bathroom")
ROOM_LABELS = {"Kitchen": "Kitchen", "Living_Room": "Living room", "Bedroom": "Bedroom",
               "Bathroom": "Bathroom"}
# Scene numbers: kitchens 1-35, living rooms 201-235, bedrooms 301-335, bathrooms 401-435.
ROOM_OFFSET = {"Kitchen": 0, "Living_Room": 200, "Bedroom": 300, "Bathroom": 400}

# Paper, Appendix B.
ROOM_TARGETS: dict[str, tuple[str, ...]] = {
    "Kitchen": ("Toaster", "Spatula", "Bread", "Mug", "CoffeeMachine", "Apple"),
    "Living_Room": ("Painting", "Laptop", "Television", "RemoteControl", "Vase", "ArmChair"),
    "Bedroom": ("Blinds", "DeskLamp", "Pillow", "AlarmClock", "CD"),
    "Bathroom": ("Mirror", "ToiletPaper", "SoapBar", "Towel", "SprayBottle"),
}

# Scene-number ranges within a room type (1-based, inclusive).
SPLITS: dict[str, tuple[int, int]] = {"train": (1, 20), "test": (21, 30), "val": (31, 35)}

MAX_STEPS = {"Living_Room": 200}  # the original evaluation: 200 in living rooms
DEFAULT_MAX_STEPS = 100


@lru_cache(maxsize=1)
def c2p_top3() -> dict[str, dict[str, list[str]]]:
    """The three likeliest parent classes of each target, per room."""
    return json.loads(_data_text("c2p_top3.json"))


def scene_number(name: str) -> int:
    if not name.startswith("FloorPlan") or not name[len("FloorPlan"):].isdigit():
        raise DitaevalError(f"unknown scene {name!r}: scene names look like FloorPlan227")
    return int(name[len("FloorPlan"):])


def room_of(name: str) -> str:
    """Room type of a scene from its number (FloorPlan1-99 kitchen, 2xx living room, ...)."""
    hundreds = scene_number(name) // 100
    rooms = {0: "Kitchen", 2: "Living_Room", 3: "Bedroom", 4: "Bathroom"}
    if hundreds not in rooms or scene_number(name) % 100 == 0:
        raise DitaevalError(f"unknown scene {name!r}: no room type has that number")
    return rooms[hundreds]


def index_in_room(name: str) -> int:
    """1-based position of the scene within its room type (FloorPlan227 -> 27)."""
    return scene_number(name) - ROOM_OFFSET[room_of(name)]


def split_of(name: str) -> str | None:
    position = index_in_room(name)
    for split, (low, high) in SPLITS.items():
        if low <= position <= high:
            return split
    return None


def split_scene_names(split: str, rooms: tuple[str, ...] = ROOMS) -> list[str]:
    """All scene names of a split, in room order then number order."""
    if split not in SPLITS:
        raise DitaevalError(f"unknown split {split!r}: use one of {', '.join(SPLITS)}")
    low, high = SPLITS[split]
    return [f"FloorPlan{ROOM_OFFSET[room] + k}" for room in rooms for k in range(low, high + 1)]


def max_steps_for(room: str) -> int:
    return MAX_STEPS.get(room, DEFAULT_MAX_STEPS)


def class_index(name: str) -> int:
    try:
        return CLASS_INDEX[name]
    except KeyError:
        raise DitaevalError(f"unknown object class {name!r}: not in all_objects_v1.txt") from None
