"""What the built-in world's houses contain: room types, their furniture, and the words for them.

Object names are Matterport categories as they appear in REVERIE's BBox files (``#`` joins words).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ObjectSpec:
    """How one kind of object is furnished into a room.

    ``place``: ``wall`` (against a wall), ``center``, ``corner``, ``ceiling``, or a relation to the
    first already placed object named ``anchor``: ``on``, ``above``, ``under``, ``beside``, ``front``.
    ``size`` is (width, height) in metres; ``z`` the height of its centre above the floor.
    """

    name: str
    prob: float
    count: tuple[int, int]
    place: str
    size: tuple[float, float]
    z: float
    anchor: str | None = None


def _spec(name, prob, place, size, z, anchor=None, count=(1, 1)) -> ObjectSpec:
    return ObjectSpec(name, prob, count, place, size, z, anchor)


ROOM_OBJECTS: dict[str, tuple[ObjectSpec, ...]] = {
    "bedroom": (
        _spec("bed", 1.0, "wall", (1.6, 0.6), 0.35),
        _spec("nightstand", 0.9, "beside", (0.5, 0.6), 0.3, "bed"),
        _spec("table#lamp", 0.7, "on", (0.3, 0.5), 0.85, "nightstand"),
        _spec("pillow", 0.9, "on", (0.5, 0.3), 0.7, "bed", (1, 3)),
        _spec("picture", 0.6, "above", (0.8, 0.6), 1.5, "bed"),
        _spec("dresser", 0.6, "wall", (1.2, 0.9), 0.45),
        _spec("mirror", 0.4, "above", (0.6, 0.8), 1.4, "dresser"),
        _spec("wardrobe", 0.4, "wall", (1.2, 2.0), 1.0),
        _spec("blanket", 0.3, "on", (1.2, 0.2), 0.65, "bed"),
        _spec("armchair", 0.25, "corner", (0.8, 0.9), 0.45),
        _spec("tv", 0.25, "wall", (1.0, 0.6), 1.3),
        _spec("rug", 0.4, "center", (1.8, 0.05), 0.02),
    ),
    "bathroom": (
        _spec("toilet", 1.0, "wall", (0.5, 0.8), 0.4),
        _spec("sink", 1.0, "wall", (0.6, 0.3), 0.85),
        _spec("mirror", 0.9, "above", (0.7, 0.9), 1.55, "sink"),
        _spec("bath#cabinet", 0.6, "under", (0.7, 0.7), 0.35, "sink"),
        _spec("bathtub", 0.6, "wall", (1.6, 0.6), 0.3),
        _spec("shower", 0.45, "corner", (0.9, 2.0), 1.0),
        _spec("towel", 0.8, "beside", (0.5, 0.7), 1.1, "sink", (1, 2)),
        _spec("toilet#paper", 0.7, "beside", (0.15, 0.15), 0.7, "toilet"),
        _spec("shower#curtain", 0.4, "front", (1.4, 1.8), 1.2, "bathtub"),
        _spec("trash#can", 0.4, "corner", (0.3, 0.4), 0.2),
        _spec("toiletry", 0.3, "on", (0.15, 0.2), 1.0, "sink"),
    ),
    "kitchen": (
        _spec("refrigerator", 1.0, "wall", (0.9, 1.8), 0.9),
        _spec("stove", 0.9, "wall", (0.8, 0.9), 0.45),
        _spec("oven", 0.6, "under", (0.7, 0.6), 0.35, "stove"),
        _spec("kitchen#cabinet", 1.0, "wall", (1.5, 0.8), 1.8, count=(1, 3)),
        _spec("kitchen#counter", 0.9, "wall", (2.0, 0.9), 0.45),
        _spec("sink", 0.9, "on", (0.7, 0.3), 0.9, "kitchen#counter"),
        _spec("microwave", 0.6, "on", (0.5, 0.3), 1.05, "kitchen#counter"),
        _spec("dishwasher", 0.4, "beside", (0.6, 0.8), 0.4, "sink"),
        _spec("kitchen#island", 0.5, "center", (1.8, 0.9), 0.45),
        _spec("stool", 0.5, "beside", (0.4, 0.7), 0.35, "kitchen#island", (1, 3)),
        _spec("trash#can", 0.3, "corner", (0.4, 0.6), 0.3),
    ),
    "living room": (
        _spec("couch", 1.0, "wall", (2.0, 0.8), 0.4),
        _spec("coffee#table", 0.9, "front", (1.1, 0.45), 0.22, "couch"),
        _spec("cushion", 0.8, "on", (0.45, 0.4), 0.6, "couch", (1, 3)),
        _spec("tv", 0.8, "wall", (1.3, 0.8), 1.2),
        _spec("armchair", 0.8, "corner", (0.8, 0.9), 0.45, count=(1, 2)),
        _spec("fireplace", 0.5, "wall", (1.4, 1.1), 0.55),
        _spec("clock", 0.3, "above", (0.4, 0.4), 1.6, "fireplace"),
        _spec("picture", 0.7, "above", (1.0, 0.7), 1.55, "couch"),
        _spec("lamp", 0.6, "corner", (0.4, 1.5), 0.75),
        _spec("side#table", 0.5, "beside", (0.5, 0.6), 0.3, "couch"),
        _spec("vase", 0.4, "on", (0.2, 0.35), 0.6, "coffee#table"),
        _spec("bookshelf", 0.4, "wall", (1.0, 1.8), 0.9),
        _spec("rug", 0.5, "center", (2.2, 0.05), 0.02),
        _spec("piano", 0.15, "wall", (1.5, 1.2), 0.6),
    ),
    "dining room": (
        _spec("dining#table", 1.0, "center", (1.8, 0.75), 0.38),
        _spec("dining#chair", 1.0, "beside", (0.5, 0.9), 0.45, "dining#table", (2, 6)),
        _spec("chandelier", 0.8, "above", (0.8, 0.6), 2.3, "dining#table"),
        _spec("vase", 0.4, "on", (0.2, 0.35), 0.95, "dining#table"),
        _spec("cabinet", 0.6, "wall", (1.6, 0.9), 0.45),
        _spec("picture", 0.6, "wall", (0.9, 0.7), 1.5, count=(1, 2)),
        _spec("plant", 0.4, "corner", (0.5, 1.0), 0.5),
    ),
    "office": (
        _spec("desk", 1.0, "wall", (1.4, 0.75), 0.38),
        _spec("office#chair", 1.0, "front", (0.6, 1.0), 0.5, "desk"),
        _spec("monitor", 0.8, "on", (0.6, 0.4), 0.95, "desk"),
        _spec("keyboard", 0.5, "on", (0.45, 0.05), 0.78, "desk"),
        _spec("bookshelf", 0.8, "wall", (1.0, 1.9), 0.95),
        _spec("printer", 0.4, "beside", (0.5, 0.4), 0.6, "desk"),
        _spec("lamp", 0.4, "on", (0.25, 0.45), 0.98, "desk"),
        _spec("book", 0.4, "on", (0.25, 0.05), 0.77, "desk"),
        _spec("chair", 0.3, "corner", (0.6, 0.9), 0.45),
    ),
    "hallway": (
        _spec("wall#sconce", 0.9, "wall", (0.3, 0.4), 1.8, count=(1, 3)),
        _spec("clothes#rack", 0.6, "wall", (0.8, 1.8), 0.9),
        _spec("umbrella", 0.4, "beside", (0.3, 0.9), 0.45, "clothes#rack"),
        _spec("shelves#with#shoes", 0.4, "wall", (0.9, 0.6), 0.3),
        _spec("picture", 0.9, "wall", (0.8, 0.6), 1.5, count=(1, 3)),
        _spec("rug", 0.4, "center", (1.0, 0.05), 0.02),
        _spec("bench", 0.3, "wall", (1.2, 0.45), 0.22),
        _spec("table", 0.3, "wall", (1.0, 0.8), 0.4),
        _spec("vase", 0.3, "on", (0.2, 0.35), 0.95, "table"),
        _spec("mirror", 0.25, "wall", (0.7, 1.0), 1.5),
    ),
    "laundry room": (
        _spec("washing#machine", 1.0, "wall", (0.65, 0.85), 0.43),
        _spec("clothes#dryer", 0.9, "beside", (0.65, 0.85), 0.43, "washing#machine"),
        _spec("shelf", 0.7, "above", (1.2, 0.3), 1.6, "washing#machine"),
        _spec("basket", 0.6, "corner", (0.5, 0.5), 0.25),
        _spec("sink", 0.4, "wall", (0.6, 0.3), 0.85),
        _spec("ironing#board", 0.3, "wall", (1.2, 0.9), 0.45),
        _spec("cabinet", 0.4, "wall", (1.0, 0.8), 1.8),
    ),
    "closet": (
        _spec("clothes", 1.0, "wall", (1.2, 1.2), 1.2, count=(1, 2)),
        _spec("shelf", 0.8, "wall", (1.0, 0.3), 1.8),
        _spec("shoes", 0.6, "corner", (0.5, 0.2), 0.1),
        _spec("box", 0.5, "on", (0.4, 0.3), 2.1, "shelf"),
        _spec("clothes#hangers", 0.4, "wall", (0.8, 0.3), 1.7),
    ),
    "entryway": (
        _spec("bench", 0.7, "wall", (1.2, 0.45), 0.22),
        _spec("shoes", 0.6, "beside", (0.5, 0.2), 0.1, "bench"),
        _spec("mirror", 0.6, "wall", (0.7, 1.0), 1.5),
        _spec("table", 0.5, "wall", (1.0, 0.8), 0.4),
        _spec("vase", 0.4, "on", (0.2, 0.35), 0.95, "table"),
        _spec("chandelier", 0.5, "ceiling", (0.7, 0.6), 2.4),
        _spec("rug", 0.5, "center", (1.2, 0.05), 0.02),
    ),
    "family room": (
        _spec("sofa", 1.0, "wall", (2.0, 0.8), 0.4),
        _spec("pillow", 0.7, "on", (0.45, 0.4), 0.6, "sofa", (1, 2)),
        _spec("tv", 0.9, "wall", (1.3, 0.8), 1.2),
        _spec("tv#stand", 0.6, "under", (1.4, 0.5), 0.25, "tv"),
        _spec("ottoman", 0.5, "front", (0.7, 0.4), 0.2, "sofa"),
        _spec("shelves", 0.5, "wall", (1.2, 1.6), 0.8),
        _spec("box", 0.4, "corner", (0.5, 0.4), 0.2),
        _spec("armchair", 0.4, "corner", (0.8, 0.9), 0.45),
    ),
    "gym": (
        _spec("treadmill", 1.0, "wall", (0.9, 1.4), 0.7),
        _spec("exercise#machine", 0.8, "wall", (1.2, 1.8), 0.9),
        _spec("mirror", 0.7, "wall", (1.6, 1.6), 1.3),
        _spec("bench", 0.6, "center", (1.2, 0.5), 0.25),
        _spec("tv", 0.4, "wall", (1.0, 0.6), 1.6),
    ),
    "staircase": (_spec("staircase#railing", 1.0, "center", (2.4, 0.9), 1.2),),
}

# Everywhere: windows on outside walls, lights overhead, the odd plant, lamp or picture.
WINDOW = _spec("window", 0.7, "wall", (1.1, 1.2), 1.5)
CURTAIN = _spec("curtain", 0.5, "beside", (0.5, 1.9), 1.2, "window")
COMMON_OBJECTS = (
    _spec("light", 0.6, "ceiling", (0.4, 0.2), 2.5),
    _spec("plant", 0.25, "corner", (0.5, 0.9), 0.45),
    _spec("picture", 0.3, "wall", (0.7, 0.5), 1.5),
    _spec("trash#can", 0.1, "corner", (0.3, 0.4), 0.2),
)
DOORWAY_SIZE = (0.9, 2.0)
STAIR_SIZE = (1.2, 1.5)

# Names too common to tell one place from another: never a route's landmark.
PLAIN_NAMES = frozenset(
    {"light", "window", "curtain", "doorway", "rug", "trash#can", "toilet#paper", "book", "keyboard", "toiletry", "box"}
)

# Rooms by typical size (largest first); the floor plans assign them biggest room first.
ROOM_SIZE_ORDER = (
    "living room",
    "family room",
    "kitchen",
    "dining room",
    "gym",
    "bedroom",
    "office",
    "entryway",
    "bathroom",
    "laundry room",
    "closet",
)
GROUND_FLOOR = ("living room", "kitchen", "dining room", "bathroom")
GROUND_EXTRA = ("office", "family room", "laundry room", "closet", "entryway", "bedroom", "gym", "bathroom")
UPPER_FLOOR = ("bedroom", "bedroom", "bathroom")
UPPER_EXTRA = ("bedroom", "office", "closet", "bathroom", "laundry room", "family room", "closet")
SINGLE_FLOOR = ("living room", "kitchen", "bedroom", "bathroom")
SINGLE_EXTRA = ("bedroom", "dining room", "office", "closet", "laundry room", "bathroom", "entryway", "family room")
SMALL_ROOMS = frozenset({"closet", "bathroom", "laundry room"})
LEAF_ROOMS = frozenset({"closet", "bathroom"})

ROOM_WORDS: dict[str, tuple[str, ...]] = {
    "living room": ("living room", "lounge", "sitting room"),
    "family room": ("family room", "tv room", "den"),
    "kitchen": ("kitchen",),
    "dining room": ("dining room", "dining area"),
    "bedroom": ("bedroom",),
    "bathroom": ("bathroom", "restroom"),
    "office": ("office", "study"),
    "hallway": ("hallway", "hall", "corridor"),
    "laundry room": ("laundry room", "laundry"),
    "closet": ("closet", "walk-in closet"),
    "entryway": ("entryway", "foyer", "entrance hall"),
    "gym": ("gym", "exercise room"),
    "staircase": ("staircase", "stairwell"),
}

OBJECT_WORDS: dict[str, tuple[str, ...]] = {
    "couch": ("couch", "sofa"),
    "tv": ("tv", "television"),
    "refrigerator": ("refrigerator", "fridge"),
    "picture": ("picture", "painting", "framed picture"),
    "washing#machine": ("washing machine", "washer"),
    "clothes#dryer": ("dryer", "clothes dryer"),
    "kitchen#counter": ("kitchen counter", "counter"),
    "staircase#railing": ("railing", "stair railing"),
    "stair": ("stairs", "staircase"),
    "doorway": ("doorway", "door"),
    "office#chair": ("office chair", "desk chair"),
    "dining#table": ("dining table", "dining room table"),
    "bath#cabinet": ("bathroom cabinet", "vanity"),
    "table#lamp": ("table lamp", "lamp"),
    "wall#sconce": ("wall sconce", "wall light", "sconce"),
    "clothes#rack": ("coat rack", "clothes rack"),
    "shelves#with#shoes": ("shoe rack", "shoe shelves"),
}

# REVERIE-style chores, by object name (default: DEFAULT_CHORES).
CHORES: dict[str, tuple[str, ...]] = {
    "picture": ("straighten", "dust", "take down"),
    "plant": ("water", "bring me", "move"),
    "lamp": ("turn on", "turn off"),
    "table#lamp": ("turn on", "switch off"),
    "tv": ("turn off", "turn on", "dust"),
    "bed": ("make", "change the sheets on"),
    "pillow": ("fluff", "bring me", "straighten"),
    "cushion": ("fluff", "straighten", "bring me"),
    "towel": ("fold", "replace", "bring me"),
    "window": ("open", "close", "clean"),
    "curtain": ("open", "close"),
    "sink": ("clean", "scrub"),
    "toilet": ("clean", "flush"),
    "bathtub": ("clean", "scrub"),
    "mirror": ("clean", "wipe"),
    "refrigerator": ("open", "clean"),
    "clothes": ("fold", "bring me"),
    "book": ("bring me", "put away"),
    "washing#machine": ("empty", "start"),
    "clothes#dryer": ("empty", "open"),
    "stove": ("clean", "turn off"),
    "oven": ("clean", "open"),
    "microwave": ("clean", "open"),
    "monitor": ("turn off", "dust"),
    "vase": ("bring me", "move", "dust"),
    "chandelier": ("dust", "turn on"),
    "shoes": ("bring me", "put away"),
    "wall#sconce": ("turn on", "turn off", "dust"),
}
DEFAULT_CHORES = ("clean", "dust", "wipe down", "check", "move")

RELATION_WORDS: dict[str, tuple[str, ...]] = {
    "on": ("on", "on top of"),
    "above": ("above", "over"),
    "under": ("under", "below"),
    "beside": ("next to", "beside"),
    "front": ("in front of",),
}

FLOOR_WORDS = (
    ("on the first floor", "downstairs", "on the ground floor", "on level one"),
    ("on the second floor", "upstairs", "on the top floor", "on level two"),
)
