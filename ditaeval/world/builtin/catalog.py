"""Object catalog and room programs of the built-in world (data, no logic).

``CATALOG[class]`` gives real-world dimensions in metres (width along the wall / local x,
height, depth / local z), the base colour (RGB 0-255) and the shape used for rendering
and for placing things on it:

- ``"box"``: a solid block; things stand on its top face.
- ``"seat"``: a seat block (full footprint, ``seat`` of the height) plus a backrest at
  the back (``back`` of the depth, full height); things sit on the seat in front of it
  (Sofa, ArmChair, Chair, Bed), or on the back part's top for a Toilet (its tank).

``ROOM_PROGRAM[room]`` lists, in placement order, what a scene of that room type holds:
``(class, probability, min_count, max_count, placement, parents)`` where placement is

- ``"wall"``: floor furniture with its back against a wall, facing the room;
- ``"free"``: free-standing floor furniture, at least ``FREE_MARGIN`` from the walls
  (``parents`` name the classes it is placed next to, e.g. chairs beside a table);
- ``"on"``: on the top surface of an instance of a parent class (first present parent
  in the listed order is the likeliest); for the targets the parents follow
  ``c2p_top3.json`` (restricted to classes that have a surface);
- ``"mount"``: on a wall with its centre at a height drawn from ``MOUNT_HEIGHT``,
  above a parent instance standing at a wall when one is listed and present;
- ``"front"``: a panel on the front face of a parent (drawers, cabinet doors, knobs);
- ``"cover"``: in front of a Window (Blinds, Curtains).
"""

from __future__ import annotations

# class: (width, height, depth, (r, g, b), shape)
CATALOG: dict[str, tuple[float, float, float, tuple[int, int, int], str]] = {
    "AlarmClock": (0.15, 0.10, 0.07, (200, 40, 40), "box"),
    "Apple": (0.08, 0.08, 0.08, (190, 20, 30), "box"),
    "ArmChair": (0.85, 0.90, 0.85, (120, 70, 50), "seat"),
    "BaseballBat": (0.07, 0.85, 0.07, (170, 130, 80), "box"),
    "BasketBall": (0.24, 0.24, 0.24, (220, 110, 30), "box"),
    "Bathtub": (1.60, 0.55, 0.75, (235, 235, 240), "box"),
    "Bed": (1.60, 0.95, 2.00, (90, 110, 160), "seat"),
    "Blinds": (1.00, 1.10, 0.03, (225, 215, 190), "box"),
    "Book": (0.20, 0.05, 0.26, (60, 90, 150), "box"),
    "Boots": (0.30, 0.40, 0.30, (70, 45, 30), "box"),
    "Bowl": (0.18, 0.08, 0.18, (230, 230, 220), "box"),
    "Box": (0.40, 0.30, 0.35, (180, 140, 90), "box"),
    "Bread": (0.30, 0.12, 0.15, (200, 150, 80), "box"),
    "ButterKnife": (0.20, 0.02, 0.03, (190, 190, 195), "box"),
    "CD": (0.13, 0.01, 0.13, (200, 200, 210), "box"),
    "Cabinet": (0.50, 0.70, 0.04, (150, 110, 70), "box"),
    "Candle": (0.07, 0.12, 0.07, (240, 230, 200), "box"),
    "Cart": (0.60, 0.90, 0.45, (150, 150, 155), "box"),
    "CellPhone": (0.07, 0.01, 0.15, (30, 30, 35), "box"),
    "Chair": (0.45, 0.90, 0.50, (140, 100, 60), "seat"),
    "Cloth": (0.30, 0.02, 0.30, (100, 160, 190), "box"),
    "CoffeeMachine": (0.25, 0.35, 0.30, (40, 40, 45), "box"),
    "CounterTop": (1.80, 0.90, 0.60, (200, 195, 185), "box"),
    "CreditCard": (0.085, 0.01, 0.055, (40, 120, 200), "box"),
    "Cup": (0.08, 0.10, 0.08, (220, 220, 235), "box"),
    "Curtains": (1.40, 2.00, 0.05, (160, 60, 70), "box"),
    "Desk": (1.20, 0.75, 0.60, (160, 120, 80), "box"),
    "DeskLamp": (0.25, 0.50, 0.25, (230, 200, 90), "box"),
    "DishSponge": (0.10, 0.04, 0.07, (240, 220, 60), "box"),
    "Drawer": (0.50, 0.20, 0.04, (130, 95, 60), "box"),
    "Dresser": (1.00, 0.80, 0.50, (110, 80, 55), "box"),
    "Egg": (0.05, 0.06, 0.05, (245, 235, 215), "box"),
    "FloorLamp": (0.40, 1.60, 0.40, (210, 190, 150), "box"),
    "Footstool": (0.40, 0.40, 0.40, (120, 90, 110), "box"),
    "Fork": (0.18, 0.02, 0.03, (190, 190, 195), "box"),
    "Fridge": (0.80, 1.80, 0.75, (225, 225, 228), "box"),
    "GarbageCan": (0.30, 0.40, 0.30, (80, 85, 90), "box"),
    "Glassbottle": (0.08, 0.30, 0.08, (60, 140, 80), "box"),
    "HandTowel": (0.30, 0.50, 0.03, (200, 220, 240), "box"),
    "HousePlant": (0.35, 0.50, 0.35, (40, 130, 50), "box"),
    "Kettle": (0.22, 0.25, 0.18, (170, 170, 175), "box"),
    "KeyChain": (0.06, 0.02, 0.06, (210, 180, 40), "box"),
    "Knife": (0.30, 0.02, 0.04, (180, 180, 190), "box"),
    "Ladle": (0.30, 0.05, 0.10, (160, 160, 170), "box"),
    "Lamp": (0.30, 0.50, 0.30, (240, 220, 160), "box"),
    "Laptop": (0.35, 0.25, 0.25, (60, 60, 70), "box"),
    "Lettuce": (0.20, 0.18, 0.20, (110, 190, 70), "box"),
    "LightSwitch": (0.08, 0.12, 0.02, (245, 245, 240), "box"),
    "Microwave": (0.50, 0.30, 0.40, (50, 50, 55), "box"),
    "Mirror": (0.60, 0.80, 0.03, (190, 210, 225), "box"),
    "Mug": (0.10, 0.10, 0.09, (180, 60, 60), "box"),
    "Newspaper": (0.30, 0.02, 0.40, (215, 215, 205), "box"),
    "NightStand": (0.50, 0.55, 0.45, (140, 100, 65), "box"),
    "Ottoman": (0.60, 0.45, 0.60, (150, 80, 70), "box"),
    "Painting": (0.80, 0.60, 0.04, (170, 120, 60), "box"),
    "Pan": (0.30, 0.06, 0.30, (45, 45, 50), "box"),
    "PaperTowelRoll": (0.12, 0.25, 0.12, (245, 245, 245), "box"),
    "Pen": (0.14, 0.01, 0.01, (30, 60, 160), "box"),
    "Pencil": (0.17, 0.01, 0.01, (230, 190, 40), "box"),
    "PepperShaker": (0.04, 0.10, 0.04, (50, 50, 50), "box"),
    "Pillow": (0.50, 0.15, 0.35, (210, 200, 230), "box"),
    "Plate": (0.25, 0.02, 0.25, (240, 240, 240), "box"),
    "Plunger": (0.15, 0.45, 0.15, (150, 40, 40), "box"),
    "Poster": (0.50, 0.70, 0.01, (60, 150, 170), "box"),
    "Pot": (0.30, 0.18, 0.30, (100, 100, 110), "box"),
    "Potato": (0.10, 0.07, 0.07, (170, 130, 80), "box"),
    "RemoteControl": (0.05, 0.025, 0.18, (35, 35, 40), "box"),
    "Safe": (0.40, 0.40, 0.40, (90, 90, 95), "box"),
    "SaltShaker": (0.04, 0.10, 0.04, (235, 235, 235), "box"),
    "ScrubBrush": (0.10, 0.30, 0.10, (60, 130, 200), "box"),
    "Shelf": (0.80, 0.03, 0.30, (170, 140, 100), "box"),
    "ShowerDoor": (0.90, 1.90, 0.04, (180, 210, 220), "box"),
    "ShowerGlass": (0.90, 1.90, 0.02, (170, 200, 215), "box"),
    "Sink": (0.50, 0.10, 0.40, (215, 220, 225), "box"),
    "SinkBasin": (0.40, 0.04, 0.30, (190, 195, 205), "box"),
    "SoapBar": (0.09, 0.03, 0.06, (240, 200, 210), "box"),
    "SoapBottle": (0.08, 0.18, 0.08, (120, 200, 160), "box"),
    "Sofa": (2.00, 0.85, 0.90, (70, 90, 120), "seat"),
    "Spatula": (0.30, 0.03, 0.07, (60, 60, 60), "box"),
    "Spoon": (0.16, 0.02, 0.03, (190, 190, 195), "box"),
    "SprayBottle": (0.10, 0.25, 0.10, (60, 170, 220), "box"),
    "Statue": (0.10, 0.20, 0.10, (200, 190, 170), "box"),
    "StoveBurner": (0.25, 0.03, 0.25, (30, 30, 30), "box"),
    "StoveKnob": (0.04, 0.04, 0.02, (20, 20, 20), "box"),
    "TableTop": (1.20, 0.75, 0.80, (150, 105, 65), "box"),
    "TeddyBear": (0.30, 0.35, 0.20, (160, 110, 70), "box"),
    "Television": (1.35, 0.80, 0.10, (20, 20, 25), "box"),
    "TennisRacket": (0.30, 0.68, 0.03, (200, 60, 60), "box"),
    "TissueBox": (0.24, 0.10, 0.12, (150, 200, 230), "box"),
    "Toaster": (0.28, 0.20, 0.18, (200, 200, 205), "box"),
    "Toilet": (0.40, 0.75, 0.70, (245, 245, 245), "seat"),
    "ToiletPaper": (0.11, 0.11, 0.11, (250, 250, 250), "box"),
    "ToiletPaperRoll": (0.12, 0.11, 0.12, (240, 240, 235), "box"),
    "Tomato": (0.08, 0.07, 0.08, (220, 40, 30), "box"),
    "Towel": (0.50, 0.80, 0.05, (90, 150, 200), "box"),
    "TowelHolder": (0.50, 0.04, 0.08, (180, 180, 185), "box"),
    "Vase": (0.08, 0.15, 0.08, (70, 140, 160), "box"),
    "Watch": (0.04, 0.01, 0.04, (180, 160, 60), "box"),
    "WateringCan": (0.30, 0.25, 0.15, (60, 150, 90), "box"),
    "Window": (1.10, 1.20, 0.03, (170, 210, 240), "box"),
    "WineBottle": (0.08, 0.32, 0.08, (90, 20, 40), "box"),
}

# Seat shapes: (seat height as a share of the height, backrest depth as a share of the depth).
SEAT_SHAPE = {"Sofa": (0.5, 0.25), "ArmChair": (0.5, 0.25), "Chair": (0.5, 0.12),
              "Bed": (0.63, 0.06), "Toilet": (0.55, 0.3)}
# Things sit on the top of the backrest (the tank), not on the seat.
SURFACE_ON_BACK = {"Toilet"}

FREE_MARGIN = 0.55  # metres between free-standing furniture and the walls
# Centre height (metres) of wall-mounted classes: (low, high).
MOUNT_HEIGHT: dict[str, tuple[float, float]] = {
    "Painting": (1.35, 1.65), "Poster": (1.3, 1.6), "Mirror": (1.35, 1.55),
    "Window": (1.3, 1.5), "LightSwitch": (1.15, 1.25), "Shelf": (0.45, 1.7),
    "Cabinet": (1.6, 1.9), "Television": (1.2, 1.5), "HandTowel": (0.9, 1.1),
    "Towel": (1.0, 1.3), "TowelHolder": (1.55, 1.65), "ToiletPaperRoll": (0.6, 0.75),
}
# Panels on a parent's front face: height of the panel centre as a share of the parent height.
FRONT_HEIGHT = {"Drawer": (0.55, 0.85), "Cabinet": (0.35, 0.4), "StoveKnob": (0.88, 0.92)}

_C2P = "parents follow c2p_top3.json"
ROOM_PROGRAM: dict[str, tuple[tuple, ...]] = {
    "Kitchen": (
        ("CounterTop", 1.0, 2, 3, "wall", ()),
        ("Fridge", 1.0, 1, 1, "wall", ()),
        ("TableTop", 0.6, 1, 1, "free", ()),
        ("Chair", 0.6, 1, 3, "free", ("TableTop",)),
        ("GarbageCan", 0.9, 1, 1, "wall", ()),
        ("Window", 0.8, 1, 2, "mount", ()),
        ("LightSwitch", 1.0, 1, 1, "mount", ()),
        ("Cabinet", 1.0, 2, 5, "front", ("CounterTop",)),
        ("Cabinet", 0.7, 1, 3, "mount", ("CounterTop",)),
        ("Drawer", 0.9, 1, 4, "front", ("CounterTop",)),
        ("StoveBurner", 1.0, 2, 4, "on", ("CounterTop",)),
        ("StoveKnob", 1.0, 2, 4, "front", ("CounterTop",)),
        ("Sink", 1.0, 1, 1, "on", ("CounterTop",)),
        ("SinkBasin", 1.0, 1, 1, "on", ("Sink",)),
        ("Microwave", 0.8, 1, 1, "on", ("CounterTop",)),
        # targets (parents: c2p_top3.json)
        ("Toaster", 0.85, 1, 1, "on", ("StoveBurner", "CounterTop", "Fridge")),
        ("Spatula", 0.85, 1, 1, "on", ("StoveBurner", "Microwave", "CounterTop")),
        ("Bread", 0.85, 1, 1, "on", ("CounterTop", "Sink", "TableTop")),
        ("Mug", 0.85, 1, 2, "on", ("Sink", "CounterTop", "StoveBurner")),
        ("CoffeeMachine", 0.85, 1, 1, "on", ("Sink", "CounterTop", "Microwave")),
        ("Apple", 0.85, 1, 2, "on", ("Sink", "CounterTop", "Fridge")),
        # distractors
        ("Pan", 0.6, 1, 1, "on", ("StoveBurner",)),
        ("Pot", 0.6, 1, 1, "on", ("StoveBurner",)),
        ("Kettle", 0.5, 1, 1, "on", ("StoveBurner", "CounterTop")),
        ("Bowl", 0.6, 1, 2, "on", ("CounterTop", "TableTop")),
        ("Plate", 0.6, 1, 2, "on", ("CounterTop", "TableTop")),
        ("Cup", 0.5, 1, 2, "on", ("CounterTop", "TableTop")),
        ("Egg", 0.5, 1, 2, "on", ("CounterTop",)),
        ("Tomato", 0.6, 1, 2, "on", ("CounterTop", "TableTop")),
        ("Potato", 0.5, 1, 2, "on", ("CounterTop",)),
        ("Lettuce", 0.5, 1, 1, "on", ("CounterTop", "TableTop")),
        ("Knife", 0.6, 1, 1, "on", ("CounterTop",)),
        ("ButterKnife", 0.5, 1, 1, "on", ("CounterTop", "TableTop")),
        ("Fork", 0.5, 1, 2, "on", ("CounterTop", "TableTop")),
        ("Spoon", 0.5, 1, 2, "on", ("CounterTop", "TableTop")),
        ("Ladle", 0.4, 1, 1, "on", ("CounterTop",)),
        ("SaltShaker", 0.6, 1, 1, "on", ("CounterTop",)),
        ("PepperShaker", 0.6, 1, 1, "on", ("CounterTop",)),
        ("SoapBottle", 0.6, 1, 1, "on", ("CounterTop",)),
        ("DishSponge", 0.6, 1, 1, "on", ("Sink", "CounterTop")),
        ("PaperTowelRoll", 0.5, 1, 1, "on", ("CounterTop",)),
        ("WineBottle", 0.4, 1, 1, "on", ("CounterTop", "TableTop")),
        ("Glassbottle", 0.4, 1, 1, "on", ("CounterTop", "TableTop")),
        ("HousePlant", 0.3, 1, 1, "on", ("CounterTop", "TableTop")),
    ),
    "Living_Room": (
        ("Sofa", 1.0, 1, 1, "wall", ()),
        ("Drawer", 0.95, 1, 2, "wall", ()),  # a low chest of drawers (TV stand)
        ("TableTop", 1.0, 1, 2, "free", ("Sofa",)),
        ("ArmChair", 0.9, 1, 2, "free", ("FloorLamp", "TableTop", "Sofa")),
        ("Chair", 0.6, 2, 4, "free", ("TableTop",)),
        ("FloorLamp", 0.8, 1, 1, "wall", ()),
        ("GarbageCan", 0.6, 1, 1, "wall", ()),
        ("Ottoman", 0.3, 1, 1, "free", ()),
        ("WateringCan", 0.2, 1, 1, "wall", ()),
        ("Window", 0.9, 1, 3, "mount", ()),
        ("LightSwitch", 1.0, 1, 1, "mount", ()),
        ("Shelf", 0.9, 2, 5, "mount", ()),
        ("Cabinet", 0.4, 1, 4, "mount", ()),
        ("Curtains", 0.4, 1, 1, "cover", ("Window",)),
        # targets (parents: c2p_top3.json)
        ("Television", 0.9, 1, 1, "mount", ("Drawer", "TableTop", "Shelf")),
        ("Painting", 0.9, 1, 2, "mount", ("Drawer", "Shelf")),
        ("Laptop", 0.85, 1, 1, "on", ("TableTop", "Drawer", "Sofa")),
        ("RemoteControl", 0.85, 1, 1, "on", ("Sofa", "TableTop", "Drawer")),
        ("Vase", 0.9, 1, 4, "on", ("Shelf", "TableTop", "Drawer")),
        # distractors
        ("Pillow", 0.8, 1, 3, "on", ("Sofa", "ArmChair")),
        ("Statue", 0.7, 1, 4, "on", ("Shelf", "TableTop", "Drawer")),
        ("Box", 0.6, 1, 1, "on", ("TableTop", "Drawer")),
        ("HousePlant", 0.7, 1, 2, "on", ("TableTop", "Drawer")),
        ("Newspaper", 0.6, 1, 1, "on", ("TableTop", "Sofa")),
        ("KeyChain", 0.6, 1, 1, "on", ("TableTop", "Drawer")),
        ("CreditCard", 0.6, 1, 1, "on", ("TableTop", "Sofa")),
        ("Book", 0.5, 1, 3, "on", ("Shelf", "TableTop")),
        ("Watch", 0.3, 1, 1, "on", ("TableTop", "Drawer")),
        ("Candle", 0.3, 1, 2, "on", ("TableTop", "Shelf")),
        ("Bowl", 0.3, 1, 1, "on", ("TableTop",)),
        ("CellPhone", 0.3, 1, 1, "on", ("Sofa", "TableTop")),
        ("Lamp", 0.3, 1, 1, "on", ("TableTop", "Drawer")),
    ),
    "Bedroom": (
        ("Bed", 1.0, 1, 1, "wall", ()),
        ("NightStand", 0.95, 1, 2, "wall", ("Bed",)),
        ("Dresser", 0.8, 1, 1, "wall", ()),
        ("Desk", 0.85, 1, 1, "wall", ()),
        ("Chair", 0.6, 1, 1, "free", ("Desk",)),
        ("GarbageCan", 0.6, 1, 1, "wall", ()),
        ("FloorLamp", 0.3, 1, 1, "wall", ()),
        ("Safe", 0.2, 1, 1, "wall", ()),
        ("Footstool", 0.2, 1, 1, "free", ()),
        ("Window", 1.0, 1, 2, "mount", ()),
        ("LightSwitch", 1.0, 1, 1, "mount", ()),
        ("Shelf", 0.8, 1, 3, "mount", ()),
        ("Mirror", 0.4, 1, 1, "mount", ("Dresser",)),
        ("Poster", 0.4, 1, 2, "mount", ()),
        ("Drawer", 0.9, 2, 4, "front", ("Dresser", "Desk", "NightStand")),
        # targets (parents: c2p_top3.json)
        ("Blinds", 0.9, 1, 2, "cover", ("Window",)),
        ("DeskLamp", 0.9, 1, 1, "on", ("Desk", "Dresser")),
        ("Pillow", 0.95, 1, 3, "on", ("Bed", "NightStand")),
        ("AlarmClock", 0.9, 1, 1, "on", ("NightStand", "Bed")),
        ("CD", 0.85, 1, 2, "on", ("Desk", "Shelf")),
        # distractors
        ("Book", 0.7, 1, 3, "on", ("Shelf", "Desk", "NightStand", "Bed")),
        ("CellPhone", 0.6, 1, 1, "on", ("Bed", "Desk", "NightStand")),
        ("Laptop", 0.5, 1, 1, "on", ("Desk", "Bed")),
        ("TeddyBear", 0.4, 1, 1, "on", ("Bed",)),
        ("KeyChain", 0.5, 1, 1, "on", ("Dresser", "NightStand")),
        ("CreditCard", 0.4, 1, 1, "on", ("Desk", "Dresser")),
        ("Pen", 0.5, 1, 2, "on", ("Desk",)),
        ("Pencil", 0.5, 1, 2, "on", ("Desk",)),
        ("Watch", 0.3, 1, 1, "on", ("NightStand", "Dresser")),
        ("Lamp", 0.4, 1, 1, "on", ("NightStand", "Dresser")),
        ("Statue", 0.3, 1, 2, "on", ("Shelf", "Dresser")),
        ("Box", 0.3, 1, 1, "on", ("Desk", "Dresser")),
        ("TissueBox", 0.3, 1, 1, "on", ("NightStand",)),
        ("Cloth", 0.3, 1, 1, "on", ("Bed",)),
        ("BaseballBat", 0.3, 1, 1, "wall", ()),
        ("BasketBall", 0.3, 1, 1, "free", ()),
        ("TennisRacket", 0.3, 1, 1, "wall", ()),
        ("Boots", 0.3, 1, 1, "wall", ()),
    ),
    "Bathroom": (
        ("Bathtub", 0.7, 1, 1, "wall", ()),
        ("CounterTop", 1.0, 1, 1, "wall", ()),
        ("Toilet", 1.0, 1, 1, "wall", ()),
        ("ShowerDoor", 0.5, 1, 1, "wall", ()),
        ("ShowerGlass", 0.3, 1, 1, "wall", ()),
        ("GarbageCan", 0.7, 1, 1, "wall", ()),
        ("Plunger", 0.5, 1, 1, "wall", ()),
        ("ScrubBrush", 0.5, 1, 1, "wall", ()),
        ("Cart", 0.2, 1, 1, "wall", ()),
        ("Footstool", 0.2, 1, 1, "free", ()),
        ("Window", 0.5, 1, 1, "mount", ()),
        ("LightSwitch", 1.0, 1, 1, "mount", ()),
        ("TowelHolder", 0.8, 1, 2, "mount", ("Bathtub", "ShowerDoor")),
        ("ToiletPaperRoll", 0.6, 1, 1, "mount", ("Toilet",)),
        ("Cabinet", 1.0, 1, 3, "front", ("CounterTop",)),
        ("Drawer", 0.7, 1, 2, "front", ("CounterTop",)),
        ("Sink", 1.0, 1, 1, "on", ("CounterTop",)),
        ("SinkBasin", 1.0, 1, 1, "on", ("Sink",)),
        # targets (parents: c2p_top3.json)
        ("Mirror", 0.95, 1, 1, "mount", ("CounterTop", "Cabinet", "Drawer")),
        ("ToiletPaper", 0.9, 1, 2, "on", ("Toilet", "CounterTop")),
        ("SoapBar", 0.9, 1, 2, "on", ("CounterTop", "Toilet")),
        ("Towel", 0.9, 1, 2, "mount", ("ShowerDoor", "Bathtub", "Drawer")),
        ("SprayBottle", 0.9, 1, 1, "on", ("CounterTop", "Toilet")),
        # distractors
        ("HandTowel", 0.7, 1, 1, "mount", ("CounterTop",)),
        ("SoapBottle", 0.7, 1, 1, "on", ("CounterTop", "Toilet")),
        ("Candle", 0.4, 1, 2, "on", ("Toilet", "Bathtub", "CounterTop")),
        ("TissueBox", 0.4, 1, 1, "on", ("Toilet", "CounterTop")),
        ("Cloth", 0.4, 1, 1, "on", ("Bathtub", "CounterTop")),
        ("Shelf", 0.3, 1, 1, "mount", ()),
    ),
}

# Interior size ranges (metres, multiples of the 0.25 m grid) per room type: (width, depth),
# and the chance of an L-shaped floor. iTHOR: bathrooms smallest, living rooms largest.
ROOM_SIZE: dict[str, tuple[tuple[float, float], tuple[float, float], float]] = {
    "Kitchen": ((4.0, 6.0), (3.5, 5.0), 0.3),
    "Living_Room": ((5.5, 7.25), (4.25, 5.5), 0.35),
    "Bedroom": ((4.0, 5.75), (3.5, 4.75), 0.25),
    "Bathroom": ((2.5, 3.5), (2.25, 3.25), 0.15),
}
# Per-room size overrides (width, height, depth) of classes whose size depends on the room.
ROOM_SIZES: dict[str, dict[str, tuple[float, float, float]]] = {
    "Living_Room": {"TableTop": (1.1, 0.45, 0.6), "Drawer": (1.4, 0.55, 0.45),
                    "Shelf": (0.9, 0.03, 0.3)},
    "Bathroom": {"CounterTop": (1.1, 0.85, 0.55), "Cabinet": (0.45, 0.55, 0.04),
                 "Window": (0.7, 0.8, 0.03)},
}
