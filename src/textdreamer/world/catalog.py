"""What SYN houses are made of: room types, their sizes and adjacency priors, and objects per room type.

All tables are plain data so that the generator, the speaker, the captioner and the plots read one
vocabulary. Object names follow the REVERIE convention (``#`` joins words: ``dining#table``).
"""

from __future__ import annotations

from dataclasses import dataclass

# ---- rooms ------------------------------------------------------------------------------------------
# Room shapes in grid cells (w, h); one viewpoint per cell. The generator drops shapes above
# WorldConfig.max_room_cells and may rotate a shape.
ROOM_SHAPES: dict[str, list[tuple[int, int]]] = {
    "entryway": [(1, 1), (1, 2)],
    "hallway": [(1, 2), (1, 3), (1, 4), (1, 5), (2, 2)],
    "living room": [(2, 2), (2, 3), (1, 3), (3, 2)],
    "kitchen": [(1, 2), (2, 2), (2, 3)],
    "dining room": [(1, 2), (2, 2)],
    "bedroom": [(1, 1), (1, 2), (2, 2), (2, 3)],
    "bathroom": [(1, 1), (1, 2)],
    "office": [(1, 1), (1, 2), (2, 2)],
    "laundry room": [(1, 1), (1, 2)],
    "garage": [(2, 2), (2, 3)],
    "closet": [(1, 1)],
    "gym": [(1, 2), (2, 2)],
    "stairs": [(1, 2)],
}

# Parent preferences: when a room of type T is placed, it is attached (by a door) to an existing room
# chosen with these weights; types absent from a row are never parents of T. Hallways are hubs.
PARENT_PRIOR: dict[str, dict[str, float]] = {
    "hallway": {"hallway": 3, "entryway": 4, "living room": 2, "stairs": 4},
    "living room": {"entryway": 4, "hallway": 3, "dining room": 2},
    "kitchen": {"dining room": 6, "hallway": 2, "living room": 2, "entryway": 0.5},
    "dining room": {"kitchen": 5, "living room": 4, "hallway": 2},
    "bedroom": {"hallway": 8, "living room": 0.5, "stairs": 1},
    "bathroom": {"bedroom": 4, "hallway": 4},
    "office": {"hallway": 3, "living room": 2, "entryway": 1},
    "laundry room": {"kitchen": 3, "hallway": 2, "garage": 2},
    "garage": {"kitchen": 2, "laundry room": 3, "entryway": 2, "hallway": 1},
    "closet": {"bedroom": 4, "hallway": 2},
    "gym": {"hallway": 2, "garage": 2, "living room": 1},
    "stairs": {"hallway": 5, "living room": 2, "entryway": 3},
}

# Extra doors between rooms that happen to share a wall: weight times WorldConfig.extra_door_prob
# (capped at 1). Pairs not listed get DEFAULT_EXTRA_DOOR. Open-plan pairs get wide openings.
EXTRA_DOOR: dict[frozenset, float] = {
    frozenset({"kitchen", "dining room"}): 2.5,
    frozenset({"living room", "dining room"}): 2.5,
    frozenset({"living room", "kitchen"}): 1.2,
    frozenset({"hallway"}): 2.0,
    frozenset({"hallway", "living room"}): 1.5,
    frozenset({"hallway", "bedroom"}): 0.6,
    frozenset({"hallway", "bathroom"}): 0.8,
    frozenset({"hallway", "entryway"}): 2.0,
    frozenset({"hallway", "office"}): 1.0,
    frozenset({"entryway", "living room"}): 1.5,
    frozenset({"bedroom"}): 0.05,
}
DEFAULT_EXTRA_DOOR = 0.2
SINGLE_DOOR = {"bathroom", "closet", "stairs"}  # rooms never given extra doors (no walking through a bathroom)
OPEN_PLAN = {
    frozenset({"kitchen", "dining room"}),
    frozenset({"living room", "dining room"}),
    frozenset({"living room", "kitchen"}),
    frozenset({"hallway"}),
    frozenset({"hallway", "entryway"}),
    frozenset({"living room", "entryway"}),
}

# The room program of a floor: required types first (in placement order), then extras drawn by weight.
GROUND_REQUIRED = ["entryway", "hallway", "living room", "kitchen", "dining room", "bathroom"]  # two-floor house
SINGLE_FLOOR_REQUIRED = [
    "entryway",
    "hallway",
    "living room",
    "kitchen",
    "bedroom",
    "bathroom",
    "dining room",
    "bedroom",
]
GROUND_EXTRA = {
    "hallway": 2,
    "office": 2,
    "laundry room": 1.5,
    "garage": 1.2,
    "bathroom": 1,
    "closet": 1,
    "gym": 0.5,
    "bedroom": 1.5,
    "living room": 0.4,
}
UPPER_REQUIRED = ["stairs", "hallway", "bedroom", "bedroom", "bathroom"]
UPPER_EXTRA = {
    "bedroom": 4,
    "bathroom": 2.5,
    "hallway": 2,
    "closet": 1.5,
    "office": 1.2,
    "gym": 0.4,
    "laundry room": 0.5,
}
PLACEMENT_RANK = {"entryway": 0, "hallway": 1, "stairs": 2, "living room": 2, "dining room": 3, "kitchen": 4}

# Words for rooms: the speaker picks synonyms, the captioner uses its own (BLIP-like) words.
ROOM_SYNONYMS: dict[str, list[str]] = {
    "entryway": ["entryway", "foyer", "entrance"],
    "hallway": ["hallway", "hall", "corridor"],
    "living room": ["living room", "lounge", "living area"],
    "kitchen": ["kitchen"],
    "dining room": ["dining room", "dining area"],
    "bedroom": ["bedroom"],
    "bathroom": ["bathroom", "restroom"],
    "office": ["office", "study"],
    "laundry room": ["laundry room", "utility room"],
    "garage": ["garage"],
    "closet": ["closet", "walk-in closet"],
    "gym": ["gym", "exercise room"],
    "stairs": ["stairs", "staircase"],
}
CAPTION_ROOM_WORD: dict[str, str] = {
    "entryway": "entryway",
    "hallway": "hallway",
    "living room": "living room",
    "kitchen": "kitchen",
    "dining room": "dining room",
    "bedroom": "bedroom",
    "bathroom": "bathroom",
    "office": "office",
    "laundry room": "laundry room",
    "garage": "garage",
    "closet": "closet",
    "gym": "gym",
    "stairs": "staircase",
}
# Rooms a captioner confuses (used at WorldConfig.caption_room_error_rate).
CONFUSABLE_ROOMS: dict[str, list[str]] = {
    "entryway": ["hallway", "living room"],
    "hallway": ["entryway", "living room"],
    "living room": ["dining room", "bedroom"],
    "kitchen": ["dining room", "laundry room"],
    "dining room": ["kitchen", "living room"],
    "bedroom": ["living room", "hotel room"],
    "bathroom": ["laundry room", "kitchen"],
    "office": ["bedroom", "living room"],
    "laundry room": ["bathroom", "kitchen"],
    "garage": ["warehouse", "laundry room"],
    "closet": ["bedroom", "laundry room"],
    "gym": ["living room", "office"],
    "stairs": ["hallway", "entryway"],
}


# ---- objects ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ObjectKind:
    """One object category: how it is named, looks, sized and placed."""

    category: str  # the speaker's word ("dining table")
    detector: str  # the dense captioner's obj_class (COCO name where one exists)
    attributes: tuple[str, ...]  # colours/materials, one is drawn per object
    width: float  # metres
    height: float  # metres
    mount: str = "floor"  # floor | wall | ceiling (sets the height of the centre)
    synonyms: tuple[str, ...] = ()  # other words the speaker and captioner may use

    @property
    def reverie_name(self) -> str:
        return self.category.replace(" ", "#")

    def centre_z(self) -> float:
        """Height of the object's centre above its floor (metres)."""
        return {"floor": self.height / 2, "wall": 1.4, "ceiling": 2.5}[self.mount]


def _k(category, detector, attributes, width, height, mount="floor", synonyms=()):
    return ObjectKind(
        category, detector, tuple(attributes.split(",")) if attributes else (), width, height, mount, tuple(synonyms)
    )


COLOURS = "red,blue,green,white,black,grey,brown,yellow"
WOODS = "wooden,white,black,glass,dark wooden"
KINDS: dict[str, ObjectKind] = {
    k.category: k
    for k in [
        _k("sofa", "couch", "red,grey,blue,brown leather,white,green", 2.0, 0.9, synonyms=("couch",)),
        _k("armchair", "chair", "red,blue,leather,striped,yellow", 0.9, 1.0),
        _k("coffee table", "dining table", WOODS, 1.1, 0.45),
        _k("tv", "tv", "large,flat,black,small", 1.2, 0.7, "wall", ("television",)),
        _k("fireplace", "fireplace", "stone,brick,white,black", 1.5, 1.2),
        _k("bookshelf", "bookshelf", "wooden,white,tall,black", 1.0, 1.9, synonyms=("bookcase",)),
        _k("plant", "potted plant", "tall,green,small,leafy", 0.5, 1.0, synonyms=("potted plant",)),
        _k("rug", "rug", "red,blue,striped,round,white", 2.0, 0.05, synonyms=("carpet",)),
        _k("painting", "painting", "large,colorful,framed,abstract,small", 1.0, 0.8, "wall", ("picture",)),
        _k("piano", "piano", "black,white,wooden", 1.5, 1.2),
        _k("fridge", "refrigerator", "white,silver,black,steel", 0.9, 1.8, synonyms=("refrigerator",)),
        _k("stove", "oven", "black,white,steel,gas", 0.8, 0.9, synonyms=("oven",)),
        _k("sink", "sink", "white,steel,double,marble", 0.7, 0.9),
        _k("kitchen island", "dining table", "marble,wooden,white,granite", 1.8, 0.9),
        _k("microwave", "microwave", "white,black,steel", 0.5, 0.3, "wall"),
        _k("dining table", "dining table", "wooden,glass,white,long,round,dark wooden", 1.8, 0.75),
        _k("chandelier", "chandelier", "crystal,gold,black,glass", 0.8, 0.6, "ceiling", ("hanging light",)),
        _k("cabinet", "cabinet", "wooden,white,glass,tall,china", 1.2, 1.6),
        _k("vase", "vase", "blue,white,glass,tall", 0.3, 0.5),
        _k("bed", "bed", "blue,white,double,king size,wooden,red", 2.0, 0.7),
        _k("lamp", "lamp", "white,tall,black,small", 0.4, 1.4),
        _k("dresser", "dresser", "wooden,white,black,tall", 1.3, 1.0, synonyms=("chest of drawers",)),
        _k("nightstand", "nightstand", "wooden,white,small,black", 0.5, 0.6, synonyms=("bedside table",)),
        _k("wardrobe", "wardrobe", "wooden,white,mirrored,tall", 1.4, 2.0),
        _k("mirror", "mirror", "large,round,tall,framed", 0.8, 1.0, "wall"),
        _k("toilet", "toilet", "white,black", 0.5, 0.8),
        _k("bathtub", "bathtub", "white,large,clawfoot", 1.7, 0.6, synonyms=("tub",)),
        _k("shower", "shower", "glass,tiled,white,walk-in", 1.0, 2.0),
        _k("towel", "towel", "white,blue,red,striped", 0.5, 0.8, "wall"),
        _k("desk", "desk", "wooden,white,black,glass,large", 1.4, 0.75),
        _k("office chair", "chair", "black,red,leather,blue", 0.6, 1.1),
        _k("computer", "laptop", "black,white,silver,large", 0.5, 0.4, synonyms=("monitor",)),
        _k("washing machine", "washing machine", "white,silver,front-loading", 0.7, 0.9, synonyms=("washer",)),
        _k("dryer", "dryer", "white,silver", 0.7, 0.9),
        _k("laundry basket", "basket", "white,wicker,blue", 0.5, 0.5, synonyms=("basket",)),
        _k("car", "car", "red,black,white,silver,blue", 4.0, 1.5),
        _k("bicycle", "bicycle", "red,blue,black,green", 1.7, 1.0, synonyms=("bike",)),
        _k("workbench", "workbench", "wooden,metal,cluttered", 2.0, 0.9),
        _k("shelves", "shelves", "metal,wooden,white,tall", 1.5, 1.8, synonyms=("shelf",)),
        _k("coat rack", "coat rack", "wooden,black,metal", 0.5, 1.8),
        _k("bench", "bench", "wooden,white,padded,black", 1.2, 0.5),
        _k("clock", "clock", "round,large,wooden,black", 0.4, 0.4, "wall"),
        _k("railing", "railing", "wooden,black,metal,white", 2.0, 1.0),
        _k("treadmill", "treadmill", "black,grey", 1.8, 1.3),
        _k("exercise bike", "bicycle", "black,red,grey", 1.2, 1.2),
        _k("weight bench", "bench", "black,red", 1.3, 0.6),
        _k("clothes rack", "clothes rack", "metal,wooden,white", 1.2, 1.6),
        _k("shoe rack", "shoe rack", "wooden,black,white", 0.9, 0.5),
        _k("window", "window", "large,tall,bay,round", 1.2, 1.3, "wall"),
        _k("chair", "chair", "wooden,white,black,red,blue", 0.5, 0.9),
        _k("trash can", "trash can", "steel,white,black", 0.4, 0.6, synonyms=("bin",)),
    ]
}

# What each room type holds: category -> weight (objects are drawn without replacement).
ROOM_OBJECTS: dict[str, dict[str, float]] = {
    "entryway": {"coat rack": 3, "bench": 2, "mirror": 2, "shoe rack": 2, "plant": 1.5, "rug": 1.5, "clock": 1},
    "hallway": {
        "painting": 3,
        "rug": 2.5,
        "plant": 2,
        "mirror": 1.5,
        "bench": 1.2,
        "clock": 1.5,
        "window": 1,
        "cabinet": 1,
        "lamp": 1,
    },
    "living room": {
        "sofa": 5,
        "tv": 3.5,
        "armchair": 3,
        "coffee table": 3,
        "fireplace": 2,
        "bookshelf": 2,
        "plant": 2,
        "rug": 1.5,
        "painting": 2,
        "piano": 1,
        "lamp": 1.5,
        "window": 1,
    },
    "kitchen": {
        "fridge": 5,
        "stove": 4,
        "sink": 3.5,
        "kitchen island": 2.5,
        "microwave": 2,
        "cabinet": 1.5,
        "trash can": 1,
        "window": 1,
        "chair": 1,
    },
    "dining room": {
        "dining table": 6,
        "chandelier": 3,
        "cabinet": 2.5,
        "vase": 2,
        "painting": 2,
        "chair": 2,
        "plant": 1,
        "window": 1,
    },
    "bedroom": {
        "bed": 8,
        "lamp": 3,
        "dresser": 3,
        "nightstand": 3,
        "wardrobe": 2.5,
        "mirror": 1.5,
        "painting": 2,
        "desk": 1,
        "armchair": 1,
        "rug": 1,
        "window": 1,
    },
    "bathroom": {
        "toilet": 5,
        "sink": 5,
        "bathtub": 3,
        "shower": 3,
        "mirror": 3,
        "towel": 2,
        "cabinet": 1,
        "trash can": 1,
    },
    "office": {
        "desk": 6,
        "office chair": 4,
        "computer": 4,
        "bookshelf": 3,
        "lamp": 2,
        "plant": 1,
        "painting": 1,
        "window": 1,
    },
    "laundry room": {"washing machine": 6, "dryer": 5, "laundry basket": 3, "sink": 2, "shelves": 2, "cabinet": 1},
    "garage": {"car": 6, "bicycle": 3, "workbench": 3, "shelves": 3, "trash can": 1},
    "closet": {"clothes rack": 5, "shelves": 3, "mirror": 2, "shoe rack": 2, "laundry basket": 1},
    "gym": {"treadmill": 5, "exercise bike": 4, "weight bench": 3, "mirror": 2, "tv": 1},
    "stairs": {"railing": 6, "painting": 3, "plant": 1.5, "window": 1.5, "clock": 0.5},
}
# Objects a captioner hallucinates (WorldConfig.caption_hallucination_rate), as the real DETR does.
HALLUCINATED = ["chair", "bed", "couch", "potted plant", "tv", "dining table", "person", "vase"]


def label(attribute: str | None, category: str) -> str:
    """``"red sofa"`` (or the bare category when there is no attribute)."""
    return f"{attribute} {category}" if attribute else category
