"""View features of the procedural buildings, decided by geometry (numpy, not jittable).

Every viewpoint has 36 views in the Matterport3D simulator's order, index = 12 * e + h, with
elevation e = 0, 1, 2 for -30, 0, +30 degrees and heading h = 0..11 for 0, 30, ..., 330 degrees
(heading 0 faces +y, clockwise). A view's vector is a mix of fixed random embeddings (`Palette`)
weighted by what the view faces:

  * rooms: five horizontal rays across the view's heading sector (-20 to +20 degrees) walk from
    the camera to the first wall, through door gaps into the rooms beyond; each room seen gets
    the ray length inside it, attenuated with distance (`_ROOM_FALLOFF`), and the wall hit gets
    a share that grows as it gets closer. These shares are normalised to sum to one. A room's
    embedding is its type's plus a per-room style, so two bedrooms look alike but not the same;
  * the floor under the downward view (its material depends on the room type: tiles in the
    kitchen, carpet in the bedroom), the ceiling in the upward view;
  * every object and door leaf in line of sight, weighted by its size, attenuated with distance
    (`_OBJECT_FALLOFF`), and by Gaussian kernels on the angle between the object and the view's
    heading and elevation, so an object shows in the two or three views around it;
  * Gaussian noise (`NOISE_STD`) and a per-viewpoint brightness gain.

Embeddings are N(0, 1) per dimension, drawn from one fixed seed (`_PALETTE_SEED`) and F, the
same for every dataset: like a fixed image encoder, they do not depend on the dataset's seed.
`DEFAULT_FEATURE_SIZE` is 64: large enough that the ~55 embeddings are nearly orthogonal, small
enough that a CPU trains on the default dataset quickly; 2048 mimics ResNet-152's size.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from egp_jax.env.synth.houses import FloorPlan, NavGraph, RoomType, first_wall_hit, line_of_sight
from egp_jax.env.synth.objects import OBJECT_KINDS, ObjectSet

__all__ = [
    "DEFAULT_FEATURE_SIZE", "ELEVATIONS", "HEADINGS", "NOISE_STD", "NUM_HEADINGS", "NUM_VIEWS", "Palette", "palette",
    "room_embeddings", "view_features",
]

DEFAULT_FEATURE_SIZE = 64
NUM_VIEWS = 36
NUM_HEADINGS = 12
ELEVATIONS = np.radians([-30.0, 0.0, 30.0])  # [3] view elevation per band e
HEADINGS = np.radians(30.0 * np.arange(NUM_HEADINGS))  # [12] view heading per index h
NOISE_STD = 0.15
_PALETTE_SEED = 20200917  # fixed: the "image encoder" is the same for every dataset
_RAY_OFFSETS = np.radians([-20.0, -10.0, 0.0, 10.0, 20.0])
_RAY_STEP = 0.35  # metres between samples along a ray
_MAX_RANGE = 15.0  # metres
_ROOM_FALLOFF = 3.0  # metres at which a room's share per metre halves
_OBJECT_FALLOFF = 2.5  # metres at which an object's weight halves
_WALL_WEIGHT = 3.0  # share of the wall hit at distance 0, in metres of room
_WALL_FALLOFF = 1.5
_WALL_PAINT = 0.3  # part of a wall's share that shows its room's look
_HEADING_WIDTH = np.radians(22.0)  # std of the heading kernel
_ELEVATION_WIDTH = np.radians(22.0)
_FLOOR_LOOK = 2.6  # metres ahead that the downward view sees the floor (1.5 m / tan 30 deg)
_STYLE_WEIGHT = 0.5  # how much one room's look differs from its type's
_DOOR_SIZE = 0.5
_DOOR_HEIGHT = 1.0
_DOWN_MIX = (0.6, 0.4)  # (floor, rooms) in the downward view
_UP_MIX = (0.6, 0.4)  # (ceiling, rooms) in the upward view

_FLOOR_MATERIAL = {
    RoomType.BATHROOM: 0, RoomType.KITCHEN: 0, RoomType.LAUNDRY_ROOM: 0,  # tiles
    RoomType.BEDROOM: 1, RoomType.CLOSET: 1, RoomType.OFFICE: 1, RoomType.FAMILY_ROOM: 1,
    RoomType.STAIRS: 1,  # carpet
    RoomType.HALLWAY: 2, RoomType.LIVING_ROOM: 2, RoomType.DINING_ROOM: 2, RoomType.GAME_ROOM: 2,  # wood
    RoomType.GYM: 3,  # concrete
}
_NUM_MATERIALS = 4
_ROOM_TYPES = tuple(RoomType)


@dataclasses.dataclass(frozen=True)
class Palette:
    """The fixed embeddings views are made of (numpy). F = feature size."""

    room: np.ndarray  # [num_room_types, F] float64, in RoomType order
    obj: np.ndarray  # [num_object_kinds, F] float64, in OBJECT_KINDS order
    floor: np.ndarray  # [4, F] float64 floor materials
    wall: np.ndarray  # [F] float64
    ceiling: np.ndarray  # [F] float64
    door: np.ndarray  # [F] float64


@functools.lru_cache(maxsize=4)
def palette(feature_size: int) -> Palette:
    """The embeddings for feature size F (the same on every call and in every dataset).

    Raises:
      ValueError: a feature size below 1.
    """
    if feature_size < 1:
        raise ValueError(f"feature_size must be positive, got {feature_size}")
    rng = np.random.default_rng([_PALETTE_SEED, feature_size])
    return Palette(
        room=rng.normal(size=(len(_ROOM_TYPES), feature_size)),
        obj=rng.normal(size=(len(OBJECT_KINDS), feature_size)),
        floor=rng.normal(size=(_NUM_MATERIALS, feature_size)),
        wall=rng.normal(size=feature_size),
        ceiling=rng.normal(size=feature_size),
        door=rng.normal(size=feature_size),
    )


def room_embeddings(rng: np.random.Generator, plan: FloorPlan, feature_size: int) -> np.ndarray:
    """[num_rooms, F] float64: each room's look, its type's embedding plus its own style."""
    pal = palette(feature_size)
    types = np.array([_ROOM_TYPES.index(r.kind) for r in plan.rooms], dtype=np.int64)
    style = rng.normal(size=(len(plan.rooms), feature_size))
    return (pal.room[types] + _STYLE_WEIGHT * style) / np.sqrt(1.0 + _STYLE_WEIGHT**2)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return np.mod(angle + np.pi, 2.0 * np.pi) - np.pi


def _room_shares(plan: FloorPlan, floor: int, origins: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What each heading sector of each viewpoint sees of the rooms of `floor`.

    Args:
      origins: [N, 2] camera positions on `floor`.

    Returns:
      room_share: [N, 12, num_rooms] float64, wall_share: [N, 12] float64 (together they sum to
      one per heading), floor_room: [N, 12] int64 room under the downward view (-1 if none).
    """
    n = len(origins)
    angles = HEADINGS[:, None] + _RAY_OFFSETS[None, :]  # [12, 5]
    dirs = np.stack([np.sin(angles), np.cos(angles)], axis=-1).reshape(-1, 2)  # [60, 2]
    dirs = np.broadcast_to(dirs[None], (n, *dirs.shape))
    hit = first_wall_hit(origins, dirs, plan.walls[floor], _MAX_RANGE)  # [N, 60]
    steps = (np.arange(int(np.ceil(_MAX_RANGE / _RAY_STEP))) + 0.5) * _RAY_STEP  # [K]
    points = origins[:, None, None, :] + steps[None, None, :, None] * dirs[:, :, None, :]  # [N, 60, K, 2]
    rooms = plan.room_at(floor, points.reshape(-1, 2)).reshape(points.shape[:3])
    weight = np.where((steps[None, None, :] < hit[:, :, None]) & (rooms >= 0),
                      _RAY_STEP / (1.0 + (steps / _ROOM_FALLOFF) ** 2)[None, None, :], 0.0)
    num_rooms = len(plan.rooms)
    share = np.zeros((n, dirs.shape[1], num_rooms))
    rays = np.arange(dirs.shape[1])
    np.add.at(share, (np.arange(n)[:, None, None], rays[None, :, None], np.maximum(rooms, 0)), weight)
    wall = _WALL_WEIGHT / (1.0 + (hit / _WALL_FALLOFF) ** 2)  # [N, 60]
    hit_points = origins[:, None, :] + (hit - 0.05)[:, :, None] * dirs
    hit_room = plan.room_at(floor, hit_points.reshape(-1, 2)).reshape(n, -1)
    # Part of a wall's share shows the room it belongs to (its paint), the rest the wall itself.
    valid = hit_room >= 0
    np.add.at(share, (np.arange(n)[:, None], rays[None, :], np.maximum(hit_room, 0)),
              np.where(valid, _WALL_PAINT * wall, 0.0))
    wall = np.where(valid, (1.0 - _WALL_PAINT) * wall, wall)
    share = share.reshape(n, NUM_HEADINGS, len(_RAY_OFFSETS), num_rooms).sum(axis=2)
    wall = wall.reshape(n, NUM_HEADINGS, len(_RAY_OFFSETS)).sum(axis=2)
    total = share.sum(axis=-1) + wall
    centre = len(_RAY_OFFSETS) // 2
    centre_dirs = dirs.reshape(n, NUM_HEADINGS, len(_RAY_OFFSETS), 2)[:, :, centre]
    look = np.clip(np.minimum(_FLOOR_LOOK, hit.reshape(n, NUM_HEADINGS, -1)[:, :, centre] - 0.05), 0.0, None)
    floor_points = origins[:, None, :] + look[:, :, None] * centre_dirs
    floor_room = plan.room_at(floor, floor_points.reshape(-1, 2)).reshape(n, -1)
    return share / total[..., None], wall / total, floor_room


def _items(
    plan: FloorPlan, objects: ObjectSet, pal: Palette
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(positions [I, 3], floors [I], sizes [I], embeddings [I, F]) of objects and door leaves."""
    doors = [d for d in plan.doors if not d.opening]
    door_pos = np.asarray([(*d.center, plan.floor_z[d.floor] + _DOOR_HEIGHT) for d in doors], dtype=np.float64)
    pos = np.concatenate([objects.position, door_pos.reshape(-1, 3)])
    floors = np.concatenate([objects.floor, np.asarray([d.floor for d in doors], dtype=np.int64)])
    object_sizes = np.asarray([OBJECT_KINDS[k].size for k in objects.kind], dtype=np.float64)
    sizes = np.concatenate([object_sizes, np.full(len(doors), _DOOR_SIZE)])
    emb = np.concatenate([pal.obj[objects.kind], np.broadcast_to(pal.door, (len(doors), pal.door.shape[0]))])
    return pos, floors, sizes, emb


def view_features(
    rng: np.random.Generator,
    plan: FloorPlan,
    graph: NavGraph,
    objects: ObjectSet,
    feature_size: int = DEFAULT_FEATURE_SIZE,
) -> np.ndarray:
    """The 36 view features of every viewpoint of a building.

    Args:
      rng: the building's feature stream (room styles, noise).
      plan, graph, objects: the building.
      feature_size: F.

    Returns:
      [V, 36, F] float32 in the graph's viewpoint order, views in simulator order 12 * e + h.
    """
    pal = palette(feature_size)
    room_emb = room_embeddings(rng, plan, feature_size)  # [num_rooms, F]
    material = np.array([_FLOOR_MATERIAL[r.kind] for r in plan.rooms], dtype=np.int64)
    item_pos, item_floor, item_size, item_emb = _items(plan, objects, pal)
    out = np.zeros((graph.num_viewpoints, 3, NUM_HEADINGS, feature_size))
    for f in range(plan.num_floors):
        on = np.flatnonzero(graph.floor == f)
        if len(on) == 0:
            continue
        cam = graph.positions[on]  # [N, 3]
        share, wall, floor_room = _room_shares(plan, f, cam[:, :2])
        rooms_seen = share @ room_emb  # [N, 12, F]
        mid = rooms_seen + wall[..., None] * pal.wall
        floor_emb = np.where((floor_room >= 0)[..., None], pal.floor[material[np.maximum(floor_room, 0)]], 0.0)
        out[on, 0] = _DOWN_MIX[0] * floor_emb + _DOWN_MIX[1] * rooms_seen
        out[on, 1] = mid
        out[on, 2] = _UP_MIX[0] * pal.ceiling + _UP_MIX[1] * rooms_seen

        here = np.flatnonzero(item_floor == f)
        if len(here):
            delta = item_pos[here][None, :, :] - cam[:, None, :]  # [N, I, 3]
            dist_xy = np.hypot(delta[..., 0], delta[..., 1])
            dist = np.sqrt(dist_xy**2 + delta[..., 2] ** 2)
            heading = np.arctan2(delta[..., 0], delta[..., 1])
            elevation = np.arctan2(delta[..., 2], dist_xy)
            seen = line_of_sight(cam[:, :2], item_pos[here, :2], plan.walls[f])
            base = np.where(seen, item_size[here][None, :] / (1.0 + (dist / _OBJECT_FALLOFF) ** 2), 0.0)  # [N, I]
            k_h = np.exp(-0.5 * (_wrap(heading[:, :, None] - HEADINGS[None, None, :]) / _HEADING_WIDTH) ** 2)
            k_e = np.exp(-0.5 * ((elevation[:, :, None] - ELEVATIONS[None, None, :]) / _ELEVATION_WIDTH) ** 2)
            k_e, k_h = k_e.transpose(0, 2, 1), k_h.transpose(0, 2, 1)  # [N, 3, I], [N, 12, I]
            weight = base[:, None, None, :] * k_e[:, :, None, :] * k_h[:, None, :, :]  # [N, 3, 12, I]
            out[on] += np.einsum("nehi,if->nehf", weight, item_emb[here])
    gain = rng.uniform(0.9, 1.1, size=(graph.num_viewpoints, 1, 1, 1))
    out = out * gain + rng.normal(0.0, NOISE_STD, size=out.shape)
    return out.reshape(graph.num_viewpoints, NUM_VIEWS, feature_size).astype(np.float32)
