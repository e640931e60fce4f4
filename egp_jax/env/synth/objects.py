"""Objects in the procedural buildings: types, where they occur, and their placement (numpy).

Each room type has a table of the objects it holds, with a probability and a maximum count
(`ROOM_OBJECTS`): beds in bedrooms, a fridge in the kitchen, a sofa in the living room. Some
objects occur anywhere (`ANYWHERE`: paintings, plants, lamps, rugs, mirrors, clocks). An object
stands against a wall (away from the door gaps) or near the middle of its room, at its type's
height; the stair flight is an object of its own, seen from both floors it joins.
"""
from __future__ import annotations

import dataclasses
import enum

import numpy as np

from egp_jax.env.synth.houses import FloorPlan, RoomType

__all__ = [
    "ANYWHERE", "OBJECT_INDEX", "OBJECT_KINDS", "R", "ROOM_OBJECTS", "STAIRCASE", "ObjectKind", "ObjectSet",
    "place_objects", "Placement",
]

R = RoomType


class Placement(enum.Enum):
    WALL = "wall"  # against a wall, facing into the room
    CENTER = "center"  # near the middle of the room
    CEILING = "ceiling"  # hanging near the middle


@dataclasses.dataclass(frozen=True)
class ObjectKind:
    """One object type: its name, where it stands and how much of a view it fills."""

    name: str  # the plain name (instructions may use synonyms, see egp_jax.env.synth.instructions)
    height: float  # metres of its centre above the floor
    depth: float  # metres from the wall to its centre (WALL placement)
    size: float  # how strongly it shows in a view at 1 m, relative to a bed (1.0)
    placement: Placement


def _kinds() -> tuple[ObjectKind, ...]:
    w, c, h = Placement.WALL, Placement.CENTER, Placement.CEILING
    return (
        ObjectKind("bed", 0.5, 1.0, 1.0, w),
        ObjectKind("nightstand", 0.5, 0.3, 0.4, w),
        ObjectKind("wardrobe", 1.0, 0.35, 0.9, w),
        ObjectKind("dresser", 0.8, 0.3, 0.7, w),
        ObjectKind("desk", 0.75, 0.4, 0.7, w),
        ObjectKind("chair", 0.5, 0.7, 0.5, c),
        ObjectKind("bookshelf", 1.0, 0.2, 0.8, w),
        ObjectKind("sofa", 0.45, 0.5, 1.0, w),
        ObjectKind("armchair", 0.45, 0.5, 0.6, w),
        ObjectKind("coffee table", 0.4, 0.0, 0.6, c),
        ObjectKind("tv", 1.1, 0.15, 0.7, w),
        ObjectKind("fireplace", 0.7, 0.2, 0.8, w),
        ObjectKind("dining table", 0.75, 0.0, 0.9, c),
        ObjectKind("fridge", 0.9, 0.35, 0.9, w),
        ObjectKind("stove", 0.9, 0.3, 0.7, w),
        ObjectKind("counter", 0.9, 0.3, 0.9, w),
        ObjectKind("sink", 0.9, 0.25, 0.5, w),
        ObjectKind("toilet", 0.4, 0.35, 0.6, w),
        ObjectKind("bathtub", 0.5, 0.4, 0.9, w),
        ObjectKind("shower", 1.2, 0.45, 0.8, w),
        ObjectKind("mirror", 1.5, 0.15, 0.5, w),
        ObjectKind("washing machine", 0.5, 0.3, 0.7, w),
        ObjectKind("dryer", 0.5, 0.3, 0.7, w),
        ObjectKind("painting", 1.6, 0.15, 0.5, w),
        ObjectKind("plant", 0.6, 0.3, 0.4, w),
        ObjectKind("lamp", 1.3, 0.3, 0.4, w),
        ObjectKind("rug", 0.02, 0.0, 0.7, c),
        ObjectKind("piano", 0.8, 0.35, 0.9, w),
        ObjectKind("treadmill", 0.7, 0.6, 0.8, w),
        ObjectKind("pool table", 0.8, 0.0, 1.0, c),
        ObjectKind("clock", 1.9, 0.15, 0.3, w),
        ObjectKind("bench", 0.45, 0.3, 0.6, w),
        ObjectKind("chandelier", 2.3, 0.0, 0.5, h),
        ObjectKind("exercise bike", 0.7, 0.6, 0.7, w),
        ObjectKind("shelf", 1.2, 0.2, 0.6, w),
        ObjectKind("staircase", 1.5, 0.0, 1.2, c),
    )


OBJECT_KINDS = _kinds()
OBJECT_INDEX = {k.name: i for i, k in enumerate(OBJECT_KINDS)}
STAIRCASE = OBJECT_INDEX["staircase"]


def _table(entries: dict[str, tuple[float, int]]) -> tuple[tuple[int, float, int], ...]:
    return tuple((OBJECT_INDEX[name], p, n) for name, (p, n) in entries.items())


# (object, probability of at least one, maximum count) per room type.
ROOM_OBJECTS = {
    R.BEDROOM: _table({"bed": (1.0, 1), "nightstand": (0.7, 2), "wardrobe": (0.5, 1), "dresser": (0.5, 1),
                       "desk": (0.2, 1), "chair": (0.25, 1), "tv": (0.2, 1), "mirror": (0.25, 1)}),
    R.BATHROOM: _table({"toilet": (0.95, 1), "sink": (0.95, 1), "mirror": (0.8, 1), "bathtub": (0.45, 1),
                        "shower": (0.55, 1)}),
    R.KITCHEN: _table({"fridge": (0.95, 1), "stove": (0.9, 1), "sink": (0.9, 1), "counter": (0.9, 2),
                       "chair": (0.2, 2)}),
    R.DINING_ROOM: _table({"dining table": (1.0, 1), "chair": (0.8, 2), "chandelier": (0.5, 1),
                           "shelf": (0.2, 1), "piano": (0.05, 1)}),
    R.LIVING_ROOM: _table({"sofa": (0.95, 2), "armchair": (0.6, 2), "coffee table": (0.8, 1), "tv": (0.7, 1),
                           "fireplace": (0.4, 1), "bookshelf": (0.3, 1), "piano": (0.12, 1)}),
    R.HALLWAY: _table({"bench": (0.15, 1), "shelf": (0.1, 1)}),
    R.OFFICE: _table({"desk": (0.95, 1), "chair": (0.9, 1), "bookshelf": (0.6, 2), "shelf": (0.2, 1)}),
    R.CLOSET: _table({"shelf": (0.8, 2)}),
    R.LAUNDRY_ROOM: _table({"washing machine": (0.95, 1), "dryer": (0.8, 1), "sink": (0.3, 1), "shelf": (0.4, 1)}),
    R.FAMILY_ROOM: _table({"sofa": (0.9, 1), "tv": (0.8, 1), "armchair": (0.5, 2), "coffee table": (0.6, 1),
                           "bookshelf": (0.3, 1)}),
    R.GAME_ROOM: _table({"pool table": (0.85, 1), "tv": (0.5, 1), "sofa": (0.5, 1), "armchair": (0.3, 1)}),
    R.GYM: _table({"treadmill": (0.85, 2), "exercise bike": (0.6, 2), "mirror": (0.6, 1), "bench": (0.5, 1)}),
    R.STAIRS: _table({}),
}
# Objects of any room except stairs and closets: probability and maximum count.
ANYWHERE = _table({"painting": (0.4, 2), "plant": (0.3, 1), "lamp": (0.25, 1), "rug": (0.25, 1),
                   "mirror": (0.08, 1), "clock": (0.1, 1)})
_NO_DECOR = (R.STAIRS, R.CLOSET)


@dataclasses.dataclass(frozen=True)
class ObjectSet:
    """The objects of one building (numpy, not jittable). O objects."""

    kind: np.ndarray  # [O] int64 index into OBJECT_KINDS
    room: np.ndarray  # [O] int64 room index in the FloorPlan
    floor: np.ndarray  # [O] int64 floor whose walls block the view of it
    position: np.ndarray  # [O, 3] float64 centre, metres

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def in_room(self, room: int) -> np.ndarray:
        """[k] int64 indices of the objects in `room` (the staircase excluded)."""
        return np.flatnonzero((self.room == room) & (self.kind != STAIRCASE))


def _door_gaps(plan: FloorPlan, room: int, vertical: bool, coord: float) -> list[tuple[float, float]]:
    return [
        (d.lo, d.hi) for k in plan.doors_of(room)
        for d in (plan.doors[k],) if d.vertical == vertical and abs(d.coord - coord) < 1e-6
    ]


def _wall_spot(rng: np.random.Generator, plan: FloorPlan, room: int, kind: ObjectKind) -> tuple[float, float] | None:
    """A point `kind.depth` in front of a wall of `room`, clear of its doors; None if none found."""
    x0, y0, x1, y1 = plan.rooms[room].rect
    walls = [(True, x0, y0, y1, +1.0), (True, x1, y0, y1, -1.0), (False, y0, x0, x1, +1.0), (False, y1, x0, x1, -1.0)]
    lengths = np.array([w[3] - w[2] for w in walls])
    depth = min(kind.depth, 0.45 * min(x1 - x0, y1 - y0))
    for _ in range(8):
        vertical, coord, lo, hi, inward = walls[int(rng.choice(4, p=lengths / lengths.sum()))]
        if hi - lo < 0.8:
            continue
        along = float(rng.uniform(lo + 0.4, hi - 0.4))
        if any(a - 0.5 < along < b + 0.5 for a, b in _door_gaps(plan, room, vertical, coord)):
            continue
        off = coord + inward * max(depth, 0.15)
        return (off, along) if vertical else (along, off)
    return None


def place_objects(rng: np.random.Generator, plan: FloorPlan) -> ObjectSet:
    """Draws and places the objects of every room of `plan`."""
    kinds, rooms, floors, positions = [], [], [], []

    def add(kind: int, room: int, floor: int, xyz: tuple[float, float, float]) -> None:
        kinds.append(kind)
        rooms.append(room)
        floors.append(floor)
        positions.append(xyz)

    for i, room in enumerate(plan.rooms):
        table = ROOM_OBJECTS[room.kind] + (() if room.kind in _NO_DECOR else ANYWHERE)
        z0 = plan.floor_z[room.floor]
        x0, y0, x1, y1 = room.rect
        for kind_index, probability, max_count in table:
            if rng.random() >= probability:
                continue
            count = 1 + int(rng.integers(max_count))
            kind = OBJECT_KINDS[kind_index]
            for _ in range(count):
                if kind.placement is Placement.WALL:
                    spot = _wall_spot(rng, plan, i, kind)
                    if spot is None:
                        continue
                else:
                    cx, cy = room.center
                    jx, jy = max(0.0, (x1 - x0) / 2 - 1.0), max(0.0, (y1 - y0) / 2 - 1.0)
                    spot = (cx + float(rng.uniform(-jx, jx)) * 0.5, cy + float(rng.uniform(-jy, jy)) * 0.5)
                add(kind_index, i, room.floor, (spot[0], spot[1], z0 + kind.height))
    if plan.stairs_rect is not None:
        # Each flight shows from both floors it joins, so it is listed once per floor.
        sx0, sy0, sx1, sy1 = plan.stairs_rect
        stairs_rooms = {r.floor: i for i, r in enumerate(plan.rooms) if r.kind is R.STAIRS}
        for f in range(plan.num_floors - 1):
            z = 0.5 * (plan.floor_z[f] + plan.floor_z[f + 1]) + 0.5
            xy = (0.5 * (sx0 + sx1), 0.5 * (sy0 + sy1))
            add(STAIRCASE, stairs_rooms[f], f, (xy[0], xy[1], z))
            add(STAIRCASE, stairs_rooms[f + 1], f + 1, (xy[0], xy[1], z))
    return ObjectSet(
        kind=np.asarray(kinds, dtype=np.int64),
        room=np.asarray(rooms, dtype=np.int64),
        floor=np.asarray(floors, dtype=np.int64),
        position=np.asarray(positions, dtype=np.float64).reshape(-1, 3),
    )
