"""Procedural buildings: floor plans, viewpoints and the navigation graph (numpy, not jittable).

A building has 1 to 3 floors over one rectangular footprint. Every floor has the layout of many
real houses: a hallway along the long axis, a strip of rooms on each side of it, and an end block
(living room, master bedroom, family room) across the far end. Room widths come from per-type
ranges (`ROOM_WIDTH`); narrow rooms of the small types may be split in depth into a front and a
back room (a closet behind a bathroom), and the stairwell is one rectangle repeated on every
floor. Doors are chosen from the shared walls by a type preference table (`_DOOR_PREFERENCE`): a
tree of the preferred doors from the hallway keeps every floor connected (so a bathroom opens off
a bedroom or the hallway, never off the kitchen), then extra doors add loops (kitchen to dining,
dining to living). Kitchen, dining, living and family rooms join by wide openings.

Viewpoints sit on a jittered grid about `VIEWPOINT_SPACING` metres apart inside each room, with
one on every stair flight and, for some doors, one in the doorway. Two viewpoints on one floor
are joined (`unobstructed`) when the segment between them crosses no wall (it may pass through a
door gap), is at most `EDGE_RADIUS` long and joins one room or two rooms that share a door (a
sight line through two aligned doors does not skip the room between); flights join the stair
landings of two floors. While the graph is not connected, a door between two components gets
an edge across (up to `REPAIR_RADIUS`) or a doorway viewpoint; every door is then crossed by an
edge where one that short exists, and degree stays at most `MAX_DEGREE`. `visible` is line of
sight within `VISIBLE_RADIUS`, a superset of `unobstructed` (the real files are asymmetric and
miss a few percent of their `unobstructed` pairs; here `visible` is symmetric). About 2.5% of
viewpoints are extra, overlapping ones marked not `included` (real data: 2.2%), with their own
`unobstructed` entries as in the real files; the readers drop them, so no path uses them.

Coordinates: x, y horizontal, z up, metres; headings follow the simulator (0 faces +y, clockwise),
so a step (dx, dy) has heading atan2(dx, dy). Positions are rounded to the 6 significant digits
the connectivity files hold, and every later computation uses the rounded values.
"""
from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np

__all__ = [
    "CAMERA_HEIGHT", "DOOR_WIDTH", "EDGE_RADIUS", "EXCLUDED_FRACTION", "MAX_DEGREE", "OPENING_WIDTH", "R",
    "REPAIR_RADIUS", "ROOM_WIDTH", "VIEWPOINT_SPACING", "VISIBLE_RADIUS", "WALL_INSET", "Door", "first_wall_hit",
    "FloorKind", "FloorPlan", "heading_of", "line_of_sight", "make_floor_plan", "make_nav_graph", "NavGraph",
    "pose_matrix", "Room", "RoomType", "round_sig",
]

VIEWPOINT_SPACING = 2.1  # metres between grid viewpoints in a room (real scans: about 2 m)
EDGE_RADIUS = 3.3  # metres: longest edge made by line of sight (real mean edge 2.3 m)
REPAIR_RADIUS = 4.5  # metres: longest edge added across a door that no edge crosses yet
VISIBLE_RADIUS = 12.0  # metres: longest line of sight recorded in `visible`
MAX_DEGREE = 13  # the real data's maximum degree
CAMERA_HEIGHT = 1.5  # metres above the floor (the real mean `height` is 1.50)
WALL_INSET = 0.45  # metres: closest a grid viewpoint comes to a wall
EXCLUDED_FRACTION = 0.025  # share of extra not-`included` viewpoints (real data: 2.2%)
DOOR_WIDTH = (0.8, 1.0)  # metres, a door leaf
OPENING_WIDTH = (1.6, 3.2)  # metres, a wide passage between open-plan rooms
_EPS = 1e-9


class RoomType(enum.Enum):
    """Room categories (a subset of the Matterport3D region labels); values are the names."""

    HALLWAY = "hallway"
    LIVING_ROOM = "living room"
    KITCHEN = "kitchen"
    DINING_ROOM = "dining room"
    BEDROOM = "bedroom"
    BATHROOM = "bathroom"
    CLOSET = "closet"
    LAUNDRY_ROOM = "laundry room"
    OFFICE = "office"
    FAMILY_ROOM = "family room"
    GAME_ROOM = "game room"
    GYM = "gym"
    STAIRS = "stairs"


R = RoomType
# (min, max) width along the hallway, metres; depth is the strip's (3.6 to 5 m).
ROOM_WIDTH = {
    R.LIVING_ROOM: (4.0, 6.0), R.KITCHEN: (3.0, 4.5), R.DINING_ROOM: (3.0, 4.2), R.BEDROOM: (3.0, 4.2),
    R.BATHROOM: (1.8, 2.6), R.CLOSET: (1.4, 2.0), R.LAUNDRY_ROOM: (1.8, 2.6), R.OFFICE: (2.6, 3.6),
    R.FAMILY_ROOM: (4.0, 5.5), R.GAME_ROOM: (4.0, 5.5), R.GYM: (3.2, 4.5), R.STAIRS: (2.3, 2.8),
}
_MIN_WIDTH = 1.6  # metres: a leftover narrower than this is absorbed by its neighbour
_MAX_SPLIT_DEPTH = 8.5  # metres: the deepest main room of a split end block
_SMALL = (R.BATHROOM, R.CLOSET, R.LAUNDRY_ROOM)
# Front (hallway side) and back rooms when a narrow small room is split in depth.
_DEPTH_SPLITS = (
    (R.BATHROOM, R.CLOSET), (R.CLOSET, R.BATHROOM), (R.LAUNDRY_ROOM, R.CLOSET), (R.BATHROOM, R.LAUNDRY_ROOM),
)
_OPEN_TYPES = frozenset({R.KITCHEN, R.DINING_ROOM, R.LIVING_ROOM, R.FAMILY_ROOM, R.HALLWAY, R.GAME_ROOM})


def _preferences() -> dict[tuple[RoomType, RoomType], int]:
    """Door preference between two room types, 0 (never, unless nothing else connects) to 3."""
    table: dict[tuple[RoomType, RoomType], int] = {}

    def put(a: RoomType, b: RoomType, score: int) -> None:
        table[(a, b)] = table[(b, a)] = score

    for t in RoomType:
        put(R.HALLWAY, t, 3)
    put(R.HALLWAY, R.CLOSET, 2)
    put(R.HALLWAY, R.HALLWAY, 0)
    put(R.KITCHEN, R.DINING_ROOM, 3)
    put(R.DINING_ROOM, R.LIVING_ROOM, 3)
    put(R.KITCHEN, R.LIVING_ROOM, 2)
    put(R.LIVING_ROOM, R.FAMILY_ROOM, 2)
    put(R.KITCHEN, R.LAUNDRY_ROOM, 2)
    put(R.BEDROOM, R.CLOSET, 3)
    put(R.BEDROOM, R.BATHROOM, 2)
    put(R.LIVING_ROOM, R.OFFICE, 1)
    put(R.LIVING_ROOM, R.STAIRS, 2)
    put(R.FAMILY_ROOM, R.GAME_ROOM, 2)
    put(R.FAMILY_ROOM, R.GYM, 1)
    put(R.GAME_ROOM, R.GYM, 1)
    put(R.BATHROOM, R.CLOSET, 1)
    put(R.LAUNDRY_ROOM, R.CLOSET, 1)
    put(R.OFFICE, R.CLOSET, 1)
    put(R.FAMILY_ROOM, R.STAIRS, 2)
    return table


_DOOR_PREFERENCE = _preferences()
# Extra doors beyond the connecting tree: probability per preference score.
_EXTRA_DOOR_PROBABILITY = {3: 0.6, 2: 0.35, 1: 0.05, 0: 0.0}


class FloorKind(enum.Enum):
    """What a floor holds: the programs in `_floor_program`."""

    HOME = "home"  # a one-floor home: living areas and bedrooms
    GROUND = "ground"  # living areas of a multi-floor home
    UPPER = "upper"  # bedrooms
    BASEMENT = "basement"  # recreation and utility rooms


@dataclasses.dataclass(frozen=True)
class Room:
    """One rectangular room."""

    kind: RoomType
    floor: int
    rect: tuple[float, float, float, float]  # x0, y0, x1, y1 metres

    @property
    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.rect
        return 0.5 * (x0 + x1), 0.5 * (y0 + y1)

    @property
    def size(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.rect
        return x1 - x0, y1 - y0


@dataclasses.dataclass(frozen=True)
class Door:
    """A gap in the wall shared by two rooms of one floor."""

    rooms: tuple[int, int]  # room indices
    floor: int
    vertical: bool  # the wall runs along y at x = coord (else along x at y = coord)
    coord: float
    lo: float  # the gap along the wall, metres
    hi: float
    opening: bool  # a wide passage without a door leaf

    @property
    def center(self) -> tuple[float, float]:
        mid = 0.5 * (self.lo + self.hi)
        return (self.coord, mid) if self.vertical else (mid, self.coord)

    def other(self, room: int) -> int:
        return self.rooms[1] if self.rooms[0] == room else self.rooms[0]


@dataclasses.dataclass(frozen=True)
class FloorPlan:
    """Rooms, doors and walls of a building (numpy, not jittable)."""

    floor_kinds: tuple[FloorKind, ...]  # [num_floors]
    floor_z: np.ndarray  # [num_floors] float64 floor elevation, metres
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    walls: tuple[np.ndarray, ...]  # per floor [W_f, 4] float64 wall segments x0, y0, x1, y1
    stairs_rect: tuple[float, float, float, float] | None  # the stairwell, on every floor

    @property
    def num_floors(self) -> int:
        return len(self.floor_kinds)

    def rooms_on(self, floor: int) -> list[int]:
        return [i for i, r in enumerate(self.rooms) if r.floor == floor]

    def room_rects(self, floor: int) -> tuple[np.ndarray, np.ndarray]:
        """([K] int room indices, [K, 4] float64 rectangles) of one floor."""
        idx = self.rooms_on(floor)
        return np.asarray(idx, dtype=np.int64), np.asarray([self.rooms[i].rect for i in idx], dtype=np.float64)

    def room_at(self, floor: int, points: np.ndarray) -> np.ndarray:
        """[P] int64 room index of each [P, 2] point on `floor` (-1 outside every room)."""
        idx, rects = self.room_rects(floor)
        x, y = points[:, 0:1], points[:, 1:2]
        inside = (x >= rects[None, :, 0]) & (x <= rects[None, :, 2])
        inside &= (y >= rects[None, :, 1]) & (y <= rects[None, :, 3])
        return np.where(inside.any(axis=1), idx[np.argmax(inside, axis=1)], -1)

    def doors_of(self, room: int) -> list[int]:
        return [i for i, d in enumerate(self.doors) if room in d.rooms]


@dataclasses.dataclass(frozen=True)
class NavGraph:
    """Viewpoints and their connectivity, in file order (numpy, not jittable). V viewpoints."""

    positions: np.ndarray  # [V, 3] float64 camera position (pose translation), file precision
    heights: np.ndarray  # [V] float64 camera height above the floor under it
    yaw: np.ndarray  # [V] float64 heading the camera's skybox faces (for the pose rotation)
    room: np.ndarray  # [V] int64 room index (for a doorway viewpoint, the first room of its door)
    floor: np.ndarray  # [V] int64 floor index (a flight viewpoint counts on its lower floor)
    door: np.ndarray  # [V] int64 door of a doorway viewpoint, -1 otherwise
    flight: np.ndarray  # [V] int64 lower floor of the stair flight a viewpoint is on, -1 otherwise
    included: np.ndarray  # [V] bool
    unobstructed: np.ndarray  # [V, V] bool symmetric, False on the diagonal
    visible: np.ndarray  # [V, V] bool symmetric, contains unobstructed

    @property
    def num_viewpoints(self) -> int:
        return int(self.positions.shape[0])

    def edges(self) -> np.ndarray:
        """[num_edges, 2] int64 undirected edges i < j among included viewpoints."""
        adj = self.unobstructed & self.included[:, None] & self.included[None, :]
        i, j = np.nonzero(np.triu(adj, 1))
        return np.stack([i, j], axis=1)


def heading_of(delta: np.ndarray) -> np.ndarray:
    """[...] radians in [0, 2 pi): the simulator heading of horizontal steps [..., >= 2] (dx, dy)."""
    return np.mod(np.arctan2(delta[..., 0], delta[..., 1]), 2.0 * np.pi)


def round_sig(values: np.ndarray, digits: int = 6) -> np.ndarray:
    """Rounds to `digits` significant digits, as the connectivity files print poses."""
    return np.array([float(f"{v:.{digits}g}") for v in np.asarray(values, dtype=np.float64).ravel()]).reshape(
        np.shape(values)
    )


# ---------------------------------------------------------------------------------------------
# Geometry on one floor.


def line_of_sight(starts: np.ndarray, ends: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Whether each segment start -> end crosses no wall.

    Only proper crossings block: a point on a wall line inside a door gap (a doorway viewpoint)
    sees both rooms, and segments that merely touch a wall's end are not blocked.

    Args:
      starts: [N, 2] points.
      ends: [M, 2] points.
      walls: [W, 4] segments x0, y0, x1, y1.

    Returns:
      [N, M] bool.
    """
    if len(walls) == 0:
        return np.ones((len(starts), len(ends)), dtype=bool)
    p = starts[:, None, None, :]  # [N, 1, 1, 2]
    r = ends[None, :, None, :] - p  # [N, M, 1, 2]
    q = walls[None, None, :, :2]  # [1, 1, W, 2]
    s = walls[None, None, :, 2:] - q
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]  # [N, M, W]
    qp = q - p
    safe = np.where(np.abs(denom) > _EPS, denom, 1.0)
    t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / safe
    u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / safe
    tol = 1e-7
    crossing = (np.abs(denom) > _EPS) & (t > tol) & (t < 1 - tol) & (u > tol) & (u < 1 - tol)
    return ~crossing.any(axis=-1)


def first_wall_hit(origins: np.ndarray, directions: np.ndarray, walls: np.ndarray, max_range: float) -> np.ndarray:
    """Distance along each ray to the first wall, capped at `max_range`.

    Args:
      origins: [N, 2] points.
      directions: [N, K, 2] unit vectors.
      walls: [W, 4] segments.

    Returns:
      [N, K] float64 metres.
    """
    if len(walls) == 0:
        return np.full(directions.shape[:2], max_range)
    p = origins[:, None, None, :]
    r = directions[:, :, None, :]
    q = walls[None, None, :, :2]
    s = walls[None, None, :, 2:] - q
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    safe = np.where(np.abs(denom) > _EPS, denom, 1.0)
    t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / safe
    u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / safe
    hit = (np.abs(denom) > _EPS) & (t > 1e-6) & (u >= 0.0) & (u <= 1.0)
    return np.minimum(np.where(hit, t, np.inf).min(axis=-1), max_range)


# ---------------------------------------------------------------------------------------------
# Floor plans.


def _floor_program(
    kind: FloorKind, rng: np.random.Generator
) -> tuple[list[list[RoomType]], list[RoomType], list[RoomType]]:
    """(strip units in placement order, end-block rooms, filler types) for one floor.

    A unit is a run of rooms kept side by side (a kitchen beside its dining room).
    """
    def pick(options: list[RoomType], low: int, high: int) -> list[RoomType]:
        n = int(rng.integers(low, high + 1))
        return [options[i] for i in rng.choice(len(options), size=min(n, len(options)), replace=False)]

    if kind is FloorKind.HOME:
        units = [[R.KITCHEN, R.DINING_ROOM]] if rng.random() < 0.7 else [[R.DINING_ROOM, R.KITCHEN]]
        units += [[R.BEDROOM] for _ in range(int(rng.integers(2, 4)))]
        units += [[R.BATHROOM] for _ in range(int(rng.integers(1, 3)))]
        units += [[t] for t in pick([R.CLOSET, R.LAUNDRY_ROOM, R.OFFICE], 1, 2)]
        end = [R.LIVING_ROOM] if rng.random() < 0.6 else [R.LIVING_ROOM, R.FAMILY_ROOM]
        fillers = [R.OFFICE, R.BEDROOM, R.BATHROOM, R.CLOSET]
    elif kind is FloorKind.GROUND:
        units = [[R.KITCHEN, R.DINING_ROOM]] if rng.random() < 0.6 else [[R.DINING_ROOM, R.KITCHEN]]
        units += [[R.BATHROOM]]
        units += [[t] for t in pick([R.OFFICE, R.LAUNDRY_ROOM, R.CLOSET, R.FAMILY_ROOM, R.BEDROOM], 1, 3)]
        end = [R.LIVING_ROOM] if rng.random() < 0.7 else [R.LIVING_ROOM, R.OFFICE]
        fillers = [R.OFFICE, R.FAMILY_ROOM, R.BATHROOM, R.LAUNDRY_ROOM]
    elif kind is FloorKind.UPPER:
        units = [[R.BEDROOM] for _ in range(int(rng.integers(2, 4)))]
        units += [[R.BATHROOM] for _ in range(int(rng.integers(1, 3)))]
        units += [[t] for t in pick([R.CLOSET, R.OFFICE, R.LAUNDRY_ROOM, R.FAMILY_ROOM], 0, 2)]
        # A master bedroom with its bathroom (or a study) across the far end.
        end = [R.BEDROOM, R.BATHROOM] if rng.random() < 0.7 else [R.BEDROOM, R.OFFICE]
        fillers = [R.BEDROOM, R.OFFICE, R.BATHROOM]
    else:
        units = [[t] for t in pick([R.GYM, R.LAUNDRY_ROOM, R.BATHROOM, R.OFFICE, R.CLOSET, R.BEDROOM], 2, 4)]
        end = [R.GAME_ROOM, R.FAMILY_ROOM] if rng.random() < 0.5 else [R.FAMILY_ROOM]
        fillers = [R.GYM, R.OFFICE, R.BEDROOM, R.LAUNDRY_ROOM]
    order = rng.permutation(len(units))
    # Keep the defining rooms (a kitchen, the first bedroom) early so that they always fit.
    first = [i for i in order if units[i][0] in (R.KITCHEN, R.DINING_ROOM)]
    units = [units[i] for i in first] + [units[i] for i in order if i not in first]
    return units, end, fillers


def _fill_strip(
    rng: np.random.Generator,
    segments: list[tuple[float, float]],
    y0: float,
    y1: float,
    hall_side_low: bool,
    queue: list[RoomType],
    fillers: list[RoomType],
) -> list[tuple[RoomType, tuple[float, float, float, float]]]:
    """Partitions strip segments [x_lo, x_hi] x [y0, y1] into rooms taken from `queue`."""
    out: list[tuple[RoomType, tuple[float, float, float, float]]] = []
    for lo, hi in segments:
        x = lo
        while hi - x > 1e-9:
            remaining = hi - x
            kind = queue[0] if queue else fillers[int(rng.integers(len(fillers)))]
            if ROOM_WIDTH[kind][0] > remaining:
                # The planned room waits for a wider gap; a small room fills this one.
                small = [t for t in _SMALL if ROOM_WIDTH[t][0] <= remaining] or [R.CLOSET]
                kind = small[int(rng.integers(len(small)))]
            elif queue:
                queue.pop(0)
            w = float(rng.uniform(*ROOM_WIDTH[kind]))
            if w >= remaining or remaining - w < _MIN_WIDTH:
                w = remaining
            x1 = hi if w == remaining else x + w
            depth = y1 - y0
            if kind in _SMALL and x1 - x <= 2.8 and depth >= 3.6 and rng.random() < 0.35:
                front, back = _DEPTH_SPLITS[int(rng.integers(len(_DEPTH_SPLITS)))]
                cut = float(rng.uniform(0.45, 0.6)) * depth
                if hall_side_low:  # the hallway is at y1 (strip below the hallway)
                    out.append((front, (x, y1 - cut, x1, y1)))
                    out.append((back, (x, y0, x1, y1 - cut)))
                else:
                    out.append((front, (x, y0, x1, y0 + cut)))
                    out.append((back, (x, y0 + cut, x1, y1)))
            else:
                out.append((kind, (x, y0, x1, y1)))
            x = x1
    return out


def _shared_wall(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[bool, float, float, float] | None:
    """(vertical, coord, lo, hi) of the wall two rectangles share, or None."""
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    tol = 1e-6
    for coord in (ax1, ax0):
        if abs(coord - bx0) < tol or abs(coord - bx1) < tol:
            lo, hi = max(ay0, by0), min(ay1, by1)
            if hi - lo > tol:
                return True, coord, lo, hi
    for coord in (ay1, ay0):
        if abs(coord - by0) < tol or abs(coord - by1) < tol:
            lo, hi = max(ax0, bx0), min(ax1, bx1)
            if hi - lo > tol:
                return False, coord, lo, hi
    return None


def _choose_doors(rng: np.random.Generator, rooms: list[Room], floor: int, hallway: int) -> list[Door]:
    """Doors of one floor: a preference tree from the hallway, then extra doors."""
    idx = [i for i, r in enumerate(rooms) if r.floor == floor]
    candidates: dict[tuple[int, int], tuple[bool, float, float, float]] = {}
    for k, a in enumerate(idx):
        for b in idx[k + 1:]:
            wall = _shared_wall(rooms[a].rect, rooms[b].rect)
            if wall is not None and wall[3] - wall[2] >= DOOR_WIDTH[1] + 0.4:
                candidates[(a, b)] = wall
    in_tree = {hallway}
    chosen: list[tuple[int, int]] = []
    while len(in_tree) < len(idx):
        best, best_score = [], -math.inf
        for (a, b) in candidates:
            if (a in in_tree) == (b in in_tree):
                continue
            score = _DOOR_PREFERENCE.get((rooms[a].kind, rooms[b].kind), 0)
            # A closet is a dead end: nothing is entered through one.
            inner = a if a in in_tree else b
            if rooms[inner].kind is R.CLOSET:
                score -= 4
            if score > best_score:
                best, best_score = [(a, b)], score
            elif score == best_score:
                best.append((a, b))
        if not best:
            raise AssertionError("floor plan rooms are not all adjacent; the layout is broken")
        pair = best[int(rng.integers(len(best)))]
        chosen.append(pair)
        in_tree.update(pair)
    for pair in candidates:
        if pair in chosen:
            continue
        a, b = pair
        if R.CLOSET in (rooms[a].kind, rooms[b].kind):
            continue
        score = _DOOR_PREFERENCE.get((rooms[a].kind, rooms[b].kind), 0)
        if rng.random() < _EXTRA_DOOR_PROBABILITY[score]:
            chosen.append(pair)
    doors = []
    for a, b in chosen:
        vertical, coord, lo, hi = candidates[(a, b)]
        opening = rooms[a].kind in _OPEN_TYPES and rooms[b].kind in _OPEN_TYPES and rng.random() < 0.8
        span = hi - lo
        if opening:
            width = min(float(rng.uniform(*OPENING_WIDTH)), span - 0.4)
        else:
            width = float(rng.uniform(*DOOR_WIDTH))
        margin = 0.2
        mid = lo + margin + width / 2 + float(rng.random()) * max(0.0, span - 2 * margin - width)
        doors.append(Door((a, b), floor, vertical, coord, mid - width / 2, mid + width / 2, opening))
    return doors


def _walls(rooms: list[Room], doors: list[Door], floor: int) -> np.ndarray:
    """[W, 4] wall segments of one floor: every room edge with its door gaps cut out."""
    segments = []
    for i, room in enumerate(rooms):
        if room.floor != floor:
            continue
        x0, y0, x1, y1 = room.rect
        edges = [(True, x0, y0, y1), (True, x1, y0, y1), (False, y0, x0, x1), (False, y1, x0, x1)]
        gaps = [d for d in doors if i in d.rooms]
        for vertical, coord, lo, hi in edges:
            pieces = [(lo, hi)]
            for d in gaps:
                if d.vertical != vertical or abs(d.coord - coord) > 1e-6:
                    continue
                pieces = [p for a, b in pieces for p in ((a, min(b, d.lo)), (max(a, d.hi), b)) if p[1] - p[0] > 1e-6]
            for a, b in pieces:
                segments.append((coord, a, coord, b) if vertical else (a, coord, b, coord))
    return np.asarray(segments, dtype=np.float64).reshape(-1, 4)


def make_floor_plan(rng: np.random.Generator, num_floors: int) -> FloorPlan:
    """A random building of `num_floors` floors (1 to 3).

    Raises:
      ValueError: num_floors outside 1..3.
    """
    if num_floors not in (1, 2, 3):
        raise ValueError(f"a building has 1 to 3 floors, got {num_floors}")
    if num_floors == 1:
        kinds = (FloorKind.HOME,)
        width = float(rng.uniform(15.0, 19.0))
    elif num_floors == 2:
        kinds = (FloorKind.GROUND, FloorKind.UPPER)
        width = float(rng.uniform(11.5, 15.5))
    else:
        kinds = (FloorKind.BASEMENT, FloorKind.GROUND, FloorKind.UPPER) if rng.random() < 0.5 else (
            FloorKind.GROUND, FloorKind.UPPER, FloorKind.UPPER)
        width = float(rng.uniform(10.5, 13.5))
    south = float(rng.uniform(3.6, 5.0))
    hall_w = float(rng.uniform(1.3, 1.8))
    north = float(rng.uniform(3.6, 5.0))
    depth = south + hall_w + north
    end_w = float(rng.uniform(4.5, 6.0))
    xe = width - end_w
    # The plan lives at an arbitrary origin, as each real scan does.
    ox, oy = (float(v) for v in rng.uniform(-12.0, 12.0, size=2))
    oz = float(rng.uniform(-1.5, 1.5))
    storey = float(rng.uniform(2.8, 3.3))
    floor_z = oz + storey * np.arange(num_floors, dtype=np.float64)

    stairs_rect = None
    stairs_south = bool(rng.random() < 0.5)
    seg_south: list[tuple[float, float]] = [(0.0, xe)]
    seg_north: list[tuple[float, float]] = [(0.0, xe)]
    if num_floors > 1:
        sw = float(rng.uniform(*ROOM_WIDTH[R.STAIRS]))
        sx = float(rng.uniform(0.0, xe - sw))
        if sx < _MIN_WIDTH:
            sx = 0.0
        elif xe - sw - sx < _MIN_WIDTH:
            sx = xe - sw
        segs = [s for s in ((0.0, sx), (sx + sw, xe)) if s[1] - s[0] > 1e-9]
        if stairs_south:
            seg_south, stairs_rect = segs, (sx, 0.0, sx + sw, south)
        else:
            seg_north, stairs_rect = segs, (sx, south + hall_w, sx + sw, depth)

    rooms: list[Room] = []
    doors: list[Door] = []
    for f, kind in enumerate(kinds):
        units, end, fillers = _floor_program(kind, rng)
        queue = [t for unit in units for t in unit]
        hallway = len(rooms)
        rooms.append(Room(R.HALLWAY, f, (0.0, south, xe, south + hall_w)))
        strips = [(seg_south, 0.0, south, True), (seg_north, south + hall_w, depth, False)]
        if rng.random() < 0.5:
            strips.reverse()
        for segments, y0, y1, below in strips:
            if rng.random() < 0.5:
                segments = segments[::-1]
            rooms += [Room(t, f, rect) for t, rect in _fill_strip(rng, segments, y0, y1, below, queue, fillers)]
        if stairs_rect is not None:
            rooms.append(Room(R.STAIRS, f, stairs_rect))
        if len(end) == 1:
            rooms.append(Room(end[0], f, (xe, 0.0, width, depth)))
        else:
            # The main end room keeps the hallway's end wall; the other takes one corner.
            # Cuts keep the main room at most _MAX_SPLIT_DEPTH deep.
            if rng.random() < 0.5:
                cut = float(rng.uniform(max(2.6, depth - _MAX_SPLIT_DEPTH), south))
                rooms.append(Room(end[0], f, (xe, cut, width, depth)))
                rooms.append(Room(end[1], f, (xe, 0.0, width, cut)))
            else:
                cut = float(rng.uniform(south + hall_w, min(depth - 2.6, _MAX_SPLIT_DEPTH)))
                rooms.append(Room(end[0], f, (xe, 0.0, width, cut)))
                rooms.append(Room(end[1], f, (xe, cut, width, depth)))
        doors += _choose_doors(rng, rooms, f, hallway)
    # Shift to the building's origin.
    rooms = [dataclasses.replace(r, rect=(r.rect[0] + ox, r.rect[1] + oy, r.rect[2] + ox, r.rect[3] + oy))
             for r in rooms]
    doors = [
        dataclasses.replace(d, coord=d.coord + (ox if d.vertical else oy), lo=d.lo + (oy if d.vertical else ox),
                            hi=d.hi + (oy if d.vertical else ox))
        for d in doors
    ]
    if stairs_rect is not None:
        stairs_rect = (stairs_rect[0] + ox, stairs_rect[1] + oy, stairs_rect[2] + ox, stairs_rect[3] + oy)
    walls = tuple(_walls(rooms, doors, f) for f in range(num_floors))
    return FloorPlan(kinds, floor_z, tuple(rooms), tuple(doors), walls, stairs_rect)


# ---------------------------------------------------------------------------------------------
# Viewpoints and the graph.


def _grid(rng: np.random.Generator, rect: tuple[float, float, float, float]) -> np.ndarray:
    """[n, 2] jittered grid points about VIEWPOINT_SPACING apart inside `rect`."""
    x0, y0, x1, y1 = rect
    out = []
    axes = []
    for lo, hi in ((x0, x1), (y0, y1)):
        n = max(1, int(round((hi - lo) / VIEWPOINT_SPACING)))
        cell = (hi - lo) / n
        centers = lo + (np.arange(n) + 0.5) * cell
        axes.append((centers, cell, lo, hi))
    for cx in axes[0][0]:
        for cy in axes[1][0]:
            p = []
            for c, (_, cell, lo, hi) in zip((cx, cy), axes):
                jitter = min(0.3, max(0.0, cell / 2 - WALL_INSET))
                v = c + rng.uniform(-jitter, jitter)
                if hi - lo > 2 * WALL_INSET:
                    v = min(max(v, lo + WALL_INSET), hi - WALL_INSET)
                else:
                    v = 0.5 * (lo + hi)
                p.append(v)
            out.append(p)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


class _Builder:
    """Accumulates viewpoints (internal helper of `make_nav_graph`)."""

    def __init__(self):
        self.xy: list[tuple[float, float]] = []
        self.z: list[float] = []
        self.height: list[float] = []
        self.room: list[int] = []
        self.floor: list[int] = []
        self.door: list[int] = []
        self.flight: list[int] = []
        self.included: list[bool] = []

    def add(self, xy, z, height, room, floor, door=-1, flight=-1, included=True) -> int:
        self.xy.append((float(xy[0]), float(xy[1])))
        self.z.append(float(z))
        self.height.append(float(height))
        self.room.append(room)
        self.floor.append(floor)
        self.door.append(door)
        self.flight.append(flight)
        self.included.append(included)
        return len(self.xy) - 1

    def __len__(self) -> int:
        return len(self.xy)


def _components(adj: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """[V] int64 component label of each node in `nodes` (others -1), by label propagation."""
    label = np.where(nodes, np.arange(len(adj)), -1)
    big = len(adj) + 1
    while True:
        nbr = np.where(adj & nodes[None, :], label[None, :], big).min(axis=1)
        new = np.where(nodes, np.minimum(label, nbr), -1)
        if np.array_equal(new, label):
            return label
        label = new


def make_nav_graph(rng: np.random.Generator, plan: FloorPlan) -> NavGraph:
    """Viewpoints, edges and visibility for a floor plan.

    The order of the viewpoints is shuffled, as the real files are in no spatial order.
    """
    b = _Builder()
    door_count = np.zeros(len(plan.rooms), dtype=np.int64)
    for d in plan.doors:
        for r in d.rooms:
            door_count[r] += 1

    def cam_height() -> float:
        return float(np.clip(rng.normal(CAMERA_HEIGHT, 0.04), 1.35, 1.65))

    for i, room in enumerate(plan.rooms):
        # A dead-end closet often has no viewpoint: scanners skip small storage rooms.
        if room.kind is R.CLOSET and door_count[i] == 1 and rng.random() < 0.4:
            continue
        for xy in _grid(rng, room.rect):
            h = cam_height()
            b.add(xy, plan.floor_z[room.floor] + h, h, i, room.floor)
    for k, d in enumerate(plan.doors):
        if not d.opening and rng.random() < 0.2:
            h = cam_height()
            b.add(d.center, plan.floor_z[d.floor] + h, h, d.rooms[0], d.floor, door=k)

    # Stair flights: from the hallway-side landing of floor f up to the far landing of f + 1.
    flight_pairs = []
    if plan.stairs_rect is not None:
        # The y of the stairwell's wall on the hallway (room 0 is floor 0's hallway).
        sy1 = plan.stairs_rect[3]
        hall_y = plan.rooms[0].rect[1] if abs(plan.rooms[0].rect[1] - sy1) < 1e-6 else plan.rooms[0].rect[3]
        for f in range(plan.num_floors - 1):
            landing = [v for v in range(len(b))
                       if plan.rooms[b.room[v]].kind is R.STAIRS and b.door[v] < 0 and b.flight[v] < 0]
            lower = [v for v in landing if b.floor[v] == f]
            upper = [v for v in landing if b.floor[v] == f + 1]
            bottom = min(lower, key=lambda v: abs(b.xy[v][1] - hall_y))
            top = max(upper, key=lambda v: abs(b.xy[v][1] - hall_y))
            rise = plan.floor_z[f + 1] - plan.floor_z[f]
            h = cam_height()
            mid_xy = 0.5 * (np.asarray(b.xy[bottom]) + np.asarray(b.xy[top]))
            stairs_room = b.room[bottom]
            mid = b.add(mid_xy, plan.floor_z[f] + 0.5 * rise + h, h, stairs_room, f, flight=f)
            flight_pairs += [(bottom, mid), (mid, top)]

    def arrays():
        return np.asarray(b.xy, dtype=np.float64), np.asarray(b.floor), np.asarray(b.flight)

    # Rooms one door apart (or the same room): an edge never skips a room, even where a line of
    # sight runs through two aligned doors.
    door_adj = np.eye(len(plan.rooms), dtype=bool)
    for d in plan.doors:
        door_adj[d.rooms[0], d.rooms[1]] = door_adj[d.rooms[1], d.rooms[0]] = True

    def geometric_edges(xy, floor, flight, radius):
        n = len(xy)
        member = np.zeros((n, len(plan.rooms)), dtype=bool)
        member[np.arange(n), np.asarray(b.room[:n])] = True
        doorway = np.flatnonzero(np.asarray(b.door[:n]) >= 0)
        for side in (0, 1):
            member[doorway, [plan.doors[b.door[v]].rooms[side] for v in doorway]] = True
        near = (member.astype(np.int64) @ door_adj.astype(np.int64) @ member.T.astype(np.int64)) > 0
        adj = np.zeros((n, n), dtype=bool)
        vis = np.zeros((n, n), dtype=bool)
        for f in range(plan.num_floors):
            on = np.flatnonzero((floor == f) & (flight < 0))
            if len(on) == 0:
                continue
            los = line_of_sight(xy[on], xy[on], plan.walls[f])
            dist = np.linalg.norm(xy[on][:, None, :] - xy[on][None, :, :], axis=-1)
            adj[np.ix_(on, on)] = los & (dist <= radius) & near[np.ix_(on, on)]
            vis[np.ix_(on, on)] = los & (dist <= VISIBLE_RADIUS)
        np.fill_diagonal(adj, False)
        np.fill_diagonal(vis, False)
        return adj, vis

    def door_sides(k: int, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Viewpoints on either side of door k (its doorway viewpoints count on both)."""
        d = plan.doors[k]
        room_arr, door_arr, flight_arr = np.asarray(b.room), np.asarray(b.door), np.asarray(b.flight)
        plain = (door_arr < 0) & (flight_arr < 0) & np.asarray(b.included)
        return (np.flatnonzero((plain & (room_arr == d.rooms[0])) | (door_arr == k)),
                np.flatnonzero((plain & (room_arr == d.rooms[1])) | (door_arr == k)))

    def closest_across(k: int, xy: np.ndarray) -> tuple[int, int, float]:
        side_a, side_b = door_sides(k, xy)
        if len(side_a) == 0 or len(side_b) == 0:
            return -1, -1, np.inf
        los = line_of_sight(xy[side_a], xy[side_b], plan.walls[plan.doors[k].floor])
        dist = np.linalg.norm(xy[side_a][:, None, :] - xy[side_b][None, :, :], axis=-1)
        dist = np.where(los & (side_a[:, None] != side_b[None, :]), dist, np.inf)
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        return int(side_a[i]), int(side_b[j]), float(dist[i, j])

    # Repair until the included graph is connected: a door between two components gets an edge
    # across (when short enough) or a doorway viewpoint joined to the nearest one on each side.
    forced = list(flight_pairs)
    for _ in range(4 * len(plan.doors) + len(plan.rooms) + 4):
        xy, floor, flight = arrays()
        adj, _ = geometric_edges(xy, floor, flight, EDGE_RADIUS)
        for a, c in forced:
            adj[a, c] = adj[c, a] = True
        inc = np.asarray(b.included)
        label = _components(adj, inc)
        if len(set(label[inc].tolist())) == 1:
            break
        room_arr = np.asarray(b.room)
        fixed = False
        for k, d in enumerate(plan.doors):
            side_a, side_b = door_sides(k, xy)
            if len(side_a) == 0 or len(side_b) == 0 or set(label[side_a].tolist()) & set(label[side_b].tolist()):
                continue
            a, c, dist = closest_across(k, xy)
            if dist <= REPAIR_RADIUS:
                forced.append((a, c))
            else:
                h = cam_height()
                v = b.add(d.center, plan.floor_z[d.floor] + h, h, d.rooms[0], d.floor, door=k)
                xy = np.asarray(b.xy, dtype=np.float64)
                for side in door_sides(k, xy):
                    side = side[side != v]
                    near = side[np.argmin(np.linalg.norm(xy[side] - xy[v], axis=-1))]
                    forced.append((v, int(near)))
            fixed = True
            break
        if not fixed:
            # Rooms without viewpoints cut the graph: give each of them one.
            for i, room in enumerate(plan.rooms):
                if not np.any(room_arr == i):
                    h = cam_height()
                    b.add(room.center, plan.floor_z[room.floor] + h, h, i, room.floor)
                    fixed = True
            if not fixed:
                raise AssertionError("cannot connect the navigation graph of a floor plan")
    else:
        raise AssertionError("navigation graph repair did not converge")

    # Every door can be walked through: one crossing edge where line of sight gave none.
    xy, floor, flight = arrays()
    adj, _ = geometric_edges(xy, floor, flight, EDGE_RADIUS)
    for a, c in forced:
        adj[a, c] = adj[c, a] = True
    for k in range(len(plan.doors)):
        side_a, side_b = door_sides(k, xy)
        if len(side_a) and len(side_b) and not adj[np.ix_(side_a, side_b)].any():
            a, c, dist = closest_across(k, xy)
            if dist <= REPAIR_RADIUS:
                forced.append((a, c))

    # Extra overlapping viewpoints that the simulator leaves out (not `included`).
    base = [v for v in range(len(b)) if b.door[v] < 0 and b.flight[v] < 0]
    for v in base:
        if rng.random() < EXCLUDED_FRACTION:
            room = plan.rooms[b.room[v]]
            x0, y0, x1, y1 = room.rect
            angle = rng.uniform(0, 2 * np.pi)
            r = rng.uniform(0.25, 0.6)
            x = min(max(b.xy[v][0] + r * math.sin(angle), x0 + 0.2), x1 - 0.2)
            y = min(max(b.xy[v][1] + r * math.cos(angle), y0 + 0.2), y1 - 0.2)
            h = float(rng.uniform(0.6, 1.6))
            b.add((x, y), plan.floor_z[room.floor] + h, h, b.room[v], room.floor, included=False)

    # Round to file precision, then build the final tables from the rounded positions.
    n = len(b)
    pos = round_sig(np.concatenate([np.asarray(b.xy), np.asarray(b.z)[:, None]], axis=1))
    xy = pos[:, :2]
    floor = np.asarray(b.floor, dtype=np.int64)
    flight = np.asarray(b.flight, dtype=np.int64)
    included = np.asarray(b.included, dtype=bool)
    adj, vis = geometric_edges(xy, floor, flight, EDGE_RADIUS)
    for a, c in forced:
        adj[a, c] = adj[c, a] = True
    if plan.stairs_rect is not None:
        # Flight viewpoints see the stairwell on both floors they join.
        in_stairwell = np.array([plan.rooms[r].kind is R.STAIRS for r in b.room])
        for v in np.flatnonzero(flight >= 0):
            f = flight[v]
            stair_vps = np.flatnonzero(in_stairwell & np.isin(floor, [f, f + 1]) & (flight < 0))
            vis[v, stair_vps] = vis[stair_vps, v] = True
        for a, c in flight_pairs:
            vis[a, c] = vis[c, a] = True
    adj &= ~np.eye(n, dtype=bool)
    _cap_degree(adj, pos, included)
    vis |= adj
    np.fill_diagonal(vis, False)

    order = rng.permutation(n)
    door = np.asarray(b.door, dtype=np.int64)
    heights = round_sig(np.asarray(b.height))
    yaw = rng.uniform(0.0, 2 * np.pi, size=n)
    return NavGraph(
        positions=pos[order],
        heights=heights[order],
        yaw=yaw,
        room=np.asarray(b.room, dtype=np.int64)[order],
        floor=floor[order],
        door=door[order],
        flight=flight[order],
        included=included[order],
        unobstructed=adj[np.ix_(order, order)],
        visible=vis[np.ix_(order, order)],
    )


def _cap_degree(adj: np.ndarray, pos: np.ndarray, included: np.ndarray) -> None:
    """Drops the longest edges of viewpoints above MAX_DEGREE when connectivity allows (in place)."""
    length = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
    for v in np.argsort(-adj.sum(axis=1), kind="stable"):
        nbrs = np.flatnonzero(adj[v])
        for u in nbrs[np.argsort(-length[v, nbrs], kind="stable")]:
            if adj[v].sum() <= MAX_DEGREE:
                break
            adj[v, u] = adj[u, v] = False
            label = _components(adj, included)
            if label[v] != label[u] and included[v] and included[u]:
                adj[v, u] = adj[u, v] = True
    if (adj & included[None, :]).sum(axis=1)[included].max(initial=0) > MAX_DEGREE:
        raise AssertionError(f"cannot keep the degree at most {MAX_DEGREE}")


def pose_matrix(position: np.ndarray, yaw: float, rng: np.random.Generator) -> list[float]:
    """The 16 row-major numbers of a camera pose, rounded as the files print them.

    The camera looks along its z axis (horizontal, at heading `yaw`) with its y axis pointing
    down, as the Matterport3D skybox poses do; a small random tilt mimics the scanner's.
    """
    s, c = math.sin(yaw), math.cos(yaw)
    rot = np.array([[c, 0.0, s], [-s, 0.0, c], [0.0, -1.0, 0.0]])
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = abs(rng.normal(0.0, 0.01))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    tilt = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
    rot = tilt @ rot
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = position
    out = round_sig(m.ravel())
    out[[3, 7, 11]] = position  # already at file precision
    out[12:] = (0.0, 0.0, 0.0, 1.0)
    return [float(v) for v in out]
