"""Navigation instructions for the procedural paths: a small grammar with synonyms (numpy, stdlib).

A path is first read as a route (`analyze_route`): a list of actions in the order they happen,
computed from the geometry:

  * `orient`: the first step's turn from the start heading, `turn`: a turn between two steps
    inside a room, both by the heading change (straight under 30 degrees, slight under 60,
    left/right under 135, around beyond; positive changes, clockwise, are right turns);
  * `exit` / `enter`: room transitions, with the turn taken at the door and whether the step
    starts in a doorway; `traverse`: walking on through a room (down a hallway); `stairs`: up or
    down a flight, or only into the stairwell;
  * `pass`: an object the step walks past (within 1.5 m of the step, seen from its start; on a
    step through a door, only one of the room being left, before the door), with the side it is
    on; a turn may be anchored at an object next to where it happens;
  * `stop`: the goal, by the nearest object (in front of it when it lies ahead), by the room, in
    a doorway, at the top or bottom of the stairs, or in a hallway outside a door or at its end.

Rooms that occur more than once on a floor are told apart as people do, when they do: "the
bedroom with the desk" (an object only that room has) or "the bedroom on your left", the first
time they name it.

`realize` turns a route into text in one of three styles, dropping parts as people do: `full`
keeps most actions, `brief` mostly the room transitions, `tail` only the last part of the route.
Clauses are joined into one to three sentences with varied connectors and two extra shapes
("walk down the hallway until you reach the kitchen", "once in the kitchen, turn left"). Every
word comes from the tables below; `vocabulary()` lists them (as R2R tokens).
"""
from __future__ import annotations

import dataclasses
import math
import re

import numpy as np

from egp_jax.env.synth.houses import FloorPlan, NavGraph, RoomType, heading_of, line_of_sight
from egp_jax.env.synth.objects import OBJECT_KINDS, ObjectSet
from egp_jax.env.tokenizer import tokenize

__all__ = ["OBJECT_NAMES", "ROOM_NAMES", "Action", "analyze_route", "describe", "realize", "turn_category",
           "vocabulary"]

R = RoomType

ROOM_NAMES = {
    R.HALLWAY: ("hallway", "hall", "corridor"),
    R.LIVING_ROOM: ("living room", "lounge", "sitting room"),
    R.KITCHEN: ("kitchen",),
    R.DINING_ROOM: ("dining room", "dining area"),
    R.BEDROOM: ("bedroom",),
    R.BATHROOM: ("bathroom", "restroom", "washroom"),
    R.CLOSET: ("closet", "storage room"),
    R.LAUNDRY_ROOM: ("laundry room", "utility room"),
    R.OFFICE: ("office", "study"),
    R.FAMILY_ROOM: ("family room", "tv room"),
    R.GAME_ROOM: ("game room", "recreation room"),
    R.GYM: ("gym", "exercise room", "workout room"),
    R.STAIRS: ("stairs", "staircase"),
}
OBJECT_NAMES = {
    "bed": ("bed",), "nightstand": ("nightstand", "bedside table"), "wardrobe": ("wardrobe",),
    "dresser": ("dresser", "chest of drawers"), "desk": ("desk",), "chair": ("chair",),
    "bookshelf": ("bookshelf", "bookcase"), "sofa": ("sofa", "couch"), "armchair": ("armchair",),
    "coffee table": ("coffee table",), "tv": ("tv", "television"), "fireplace": ("fireplace",),
    "dining table": ("dining table", "table"), "fridge": ("fridge", "refrigerator"),
    "stove": ("stove", "oven"), "counter": ("counter", "kitchen counter"), "sink": ("sink",),
    "toilet": ("toilet",), "bathtub": ("bathtub", "tub"), "shower": ("shower",), "mirror": ("mirror",),
    "washing machine": ("washing machine", "washer"), "dryer": ("dryer",),
    "painting": ("painting", "picture"), "plant": ("plant", "potted plant"), "lamp": ("lamp",),
    "rug": ("rug",), "piano": ("piano",), "treadmill": ("treadmill",), "pool table": ("pool table",),
    "clock": ("clock",), "bench": ("bench",), "chandelier": ("chandelier",),
    "exercise bike": ("exercise bike",), "shelf": ("shelf", "shelves"), "staircase": ("staircase",),
}
# Objects too flat, high or small to be a landmark people name.
_NOT_LANDMARKS = frozenset({"staircase", "rug", "chandelier", "clock"})

WALK = ("walk", "go", "head", "move")
SIDES = ("left", "right")
STRAIGHT = ("go straight", "walk straight", "head straight", "walk forward", "go forward", "continue straight")
TURN = ("turn {d}", "make a {d}", "take a {d}", "go {d}")
SLIGHT = ("turn slightly {d}", "bear {d}", "veer {d}")
AROUND = ("turn around", "turn back around")
ENTER = ("{walk} into the {room}", "enter the {room}", "step into the {room}")
ENTER_TURN = ("{turn} into the {room}", "{turn} and enter the {room}", "{turn} and {walk} into the {room}")
ENTER_DOORWAY = ("{walk} through the doorway into the {room}", "{walk} through the door into the {room}",
                 "pass through the doorway into the {room}")
EXIT = ("exit the {room}", "leave the {room}", "{walk} out of the {room}")
TRAVERSE_HALL = ("{walk} down the {room}", "{walk} along the {room}", "continue down the {room}")
TRAVERSE = ("{walk} through the {room}", "{walk} across the {room}", "continue through the {room}")
STAIRS_UP = ("{walk} up the stairs", "climb the stairs", "take the stairs up", "go upstairs")
STAIRS_DOWN = ("{walk} down the stairs", "take the stairs down", "go downstairs")
STAIRS_TO = ("{walk} to the stairs", "{walk} towards the staircase")
PASS = ("{walk} past the {obj}", "pass the {obj}", "{walk} by the {obj}")
PASS_SIDE = ("{walk} past the {obj} on your {side}", "pass the {obj} on your {side}", "keep the {obj} on your {side}")
TURN_AT = ("{turn} at the {obj}", "{turn} after the {obj}")
STOP_OBJECT = ("stop next to the {obj}", "stop by the {obj}", "wait beside the {obj}", "stop near the {obj}",
               "wait next to the {obj}", "stop beside the {obj}")
STOP_FRONT = ("stop in front of the {obj}", "wait in front of the {obj}", "stop facing the {obj}")
STOP_ROOM = ("stop in the {room}", "wait in the {room}", "stop inside the {room}", "wait inside the {room}")
STOP_ENTRY = ("stop just inside the {room}", "stop as soon as you enter the {room}",
              "wait at the entrance of the {room}")
STOP_DOORWAY = ("stop in the doorway", "wait in the doorway", "stop in the doorway of the {room}",
                "wait at the door of the {room}")
STOP_TOP = ("stop at the top of the stairs", "wait at the top of the stairs")
STOP_BOTTOM = ("stop at the bottom of the stairs", "wait at the bottom of the stairs")
STOP_ON_STAIRS = ("stop halfway {dir} the stairs", "wait on the stairs")
STOP_OUTSIDE = ("stop outside the {room}", "wait outside the {room}", "stop by the door to the {room}")
STOP_END = ("stop at the end of the {room}", "wait at the end of the {room}")
STOP_GENERIC = ("stop there", "wait there")
UNTIL = ("{clause} until you reach the {room}", "{clause} until you get to the {room}")
ONCE = ("once in the {room}, {clause}", "once you are in the {room}, {clause}", "when you reach the {room}, {clause}",
        "after entering the {room}, {clause}")
ROOM_WITH = "{room} with the {obj}"
ROOM_SIDE = ("{room} on your {side}", "{room} on the {side}")
CONNECTORS = (" and ", ", then ", " then ", ", and then ")
STAIRS_DIRECTIONS = ("up", "down")

STYLES = ("full", "brief", "tail")
STYLE_WEIGHTS = (0.5, 0.3, 0.2)
# Probability that an action is left out, by style (`stop` is always kept).
_DROP = {
    "full": {"orient": 0.2, "turn": 0.1, "exit": 0.35, "enter": 0.05, "traverse": 0.25, "stairs": 0.0, "pass": 0.45},
    "brief": {"orient": 0.4, "turn": 0.35, "exit": 0.6, "enter": 0.2, "traverse": 0.6, "stairs": 0.1, "pass": 0.85},
}
_DROP["tail"] = _DROP["full"]
_STRAIGHT_DEG, _SLIGHT_DEG, _TURN_DEG = 30.0, 60.0, 135.0
_PASS_DISTANCE = 1.5  # metres from the step
_NEAR_GOAL = 2.0  # metres: objects that can name the stop place
_NEAR_DOOR = 1.8  # metres: a door that can name a stop place in a hallway
_NEAR_TURN = 1.5  # metres: an object that can anchor a turn ("turn left at the sofa")
_FACING_DEG = 45.0
_STAIRS_PLACE = -1  # the stairwell, all floors together


def vocabulary() -> frozenset[str]:
    """Every R2R token the grammar can produce (slots like `{room}` excluded)."""
    texts: list[str] = [
        *WALK, *SIDES, *STRAIGHT, *TURN, *SLIGHT, *AROUND, *ENTER, *ENTER_TURN, *ENTER_DOORWAY, *EXIT, *TRAVERSE_HALL,
        *TRAVERSE, *STAIRS_UP, *STAIRS_DOWN, *STAIRS_TO, *PASS, *PASS_SIDE, *TURN_AT, *STOP_OBJECT, *STOP_FRONT,
        *STOP_ROOM, *STOP_ENTRY, *STOP_DOORWAY, *STOP_TOP, *STOP_BOTTOM, *STOP_ON_STAIRS, *STOP_OUTSIDE, *STOP_END,
        *STOP_GENERIC, *UNTIL, *ONCE, ROOM_WITH, *ROOM_SIDE, *CONNECTORS, *STAIRS_DIRECTIONS, ".",
    ]
    texts += [n for names in ROOM_NAMES.values() for n in names]
    texts += [n for names in OBJECT_NAMES.values() for n in names]
    words: set[str] = set()
    for text in texts:
        words.update(tokenize(re.sub(r"\{\w+\}", " ", text)))
    return frozenset(words)


@dataclasses.dataclass(frozen=True)
class Action:
    """One step of a route description."""

    kind: str  # orient, turn, exit, enter, traverse, stairs, pass, stop
    turn: str = ""  # straight, slight_left, left, around, ... ("" when not known)
    room: int = -1  # room index (enter, exit, traverse; stop by room or doorway)
    obj: int = -1  # object index (pass, turn at, stop by object)
    side: str = ""  # left / right (pass; enter: where the door is)
    detail: str = ""  # stairs: up, down, to; stop: object, front, room, entry, doorway, outside, end, top,
    # bottom, on_stairs
    doorway: bool = False  # enter: the step starts in a doorway


def turn_category(degrees: float) -> str:
    """straight / slight_left / slight_right / left / right / around for a heading change."""
    a = abs(degrees)
    side = "right" if degrees > 0 else "left"
    if a < _STRAIGHT_DEG:
        return "straight"
    if a < _SLIGHT_DEG:
        return f"slight_{side}"
    if a < _TURN_DEG:
        return side
    return "around"


def _wrap_deg(angle: float) -> float:
    return (angle + 180.0) % 360.0 - 180.0


def _places(plan: FloorPlan, graph: NavGraph, path: list[int]) -> list[int]:
    """The place of each path viewpoint: its room, the stairwell, or for a doorway the room the
    walker is still in (the door's room on the other side from where the path goes next)."""
    def base(v: int) -> int:
        return _STAIRS_PLACE if plan.rooms[int(graph.room[v])].kind is R.STAIRS else int(graph.room[v])

    out: list[int] = []
    for i, v in enumerate(path):
        d = int(graph.door[v])
        if d < 0:
            out.append(base(v))
        elif i > 0:
            out.append(out[-1])
        else:
            rooms = plan.doors[d].rooms
            ahead = base(path[1]) if len(path) > 1 else rooms[0]
            out.append(rooms[1] if ahead == rooms[0] else rooms[0])
    return out


def _landmark_passed(plan, graph, objects, a: int, b: int, room: int, until: float) -> tuple[int, str]:
    """(object, side) of `room` that the step a -> b walks past before fraction `until` of it,
    or (-1, "")."""
    pa, pb = graph.positions[a, :2], graph.positions[b, :2]
    step = pb - pa
    length2 = float(step @ step)
    if length2 < 1e-6:
        return -1, ""
    cands = [o for o in objects.in_room(room) if OBJECT_KINDS[objects.kind[o]].name not in _NOT_LANDMARKS]
    if not cands:
        return -1, ""
    cands = np.asarray(cands)
    rel = objects.position[cands, :2] - pa
    t = rel @ step / length2
    perp = np.abs(rel[:, 0] * step[1] - rel[:, 1] * step[0]) / math.sqrt(length2)
    seen = line_of_sight(pa[None], objects.position[cands, :2], plan.walls[int(graph.floor[a])])[0]
    ok = seen & (t > 0.15) & (t < until) & (perp < _PASS_DISTANCE)
    if not ok.any():
        return -1, ""
    sizes = np.array([OBJECT_KINDS[objects.kind[o]].size for o in cands])
    score = np.where(ok, sizes / (0.5 + perp), -np.inf)
    k = int(np.argmax(score))
    cross = step[0] * rel[k, 1] - step[1] * rel[k, 0]
    return int(cands[k]), ("left" if cross > 0 else "right")


def _landmark_near(plan, graph, objects, v: int, room: int, radius: float) -> int:
    """The most salient landmark object of `room` within `radius` of viewpoint v, or -1."""
    if room < 0:
        return -1
    cands = [o for o in objects.in_room(room) if OBJECT_KINDS[objects.kind[o]].name not in _NOT_LANDMARKS]
    if not cands:
        return -1
    cands = np.asarray(cands)
    dist = np.linalg.norm(objects.position[cands, :2] - graph.positions[v, :2], axis=-1)
    walls = plan.walls[int(graph.floor[v])]
    seen = line_of_sight(graph.positions[v:v + 1, :2], objects.position[cands, :2], walls)[0]
    sizes = np.array([OBJECT_KINDS[objects.kind[o]].size for o in cands])
    score = np.where(seen & (dist <= radius), sizes / (0.3 + dist), -np.inf)
    k = int(np.argmax(score))
    return int(cands[k]) if np.isfinite(score[k]) else -1


def analyze_route(
    plan: FloorPlan, graph: NavGraph, objects: ObjectSet, path: list[int], heading: float
) -> list[Action]:
    """The actions along `path` (NavGraph indices) from start `heading` (radians); see module doc."""
    pos = graph.positions[path]
    n = len(path) - 1
    step_heading = np.degrees(heading_of(pos[1:, :2] - pos[:-1, :2]))  # [n]
    previous = np.concatenate([[math.degrees(heading)], step_heading[:-1]])
    turns = [_wrap_deg(float(a - b)) for a, b in zip(step_heading, previous)]
    places = _places(plan, graph, path)
    actions: list[Action] = [Action("orient", turn=turn_category(turns[0]))]

    def stairs_direction(i: int) -> str:
        """Up, down or to for the stairwell stretch of the path starting at viewpoint i."""
        j = i
        while j + 1 <= n and places[j + 1] == _STAIRS_PLACE:
            j += 1
        dz = pos[j, 2] - pos[max(i - 1, 0), 2]
        return "up" if dz > 1.0 else "down" if dz < -1.0 else "to"

    if places[0] == _STAIRS_PLACE and stairs_direction(0) != "to":
        actions.append(Action("stairs", detail=stairs_direction(0)))
    traversed: set[int] = set()
    passed: set[int] = set()

    def add_pass(a: int, b: int, room: int, until: float) -> None:
        obj, side = _landmark_passed(plan, graph, objects, a, b, room, until)
        if obj >= 0 and obj not in passed:
            passed.add(obj)
            actions.append(Action("pass", obj=obj, side=side))

    for i in range(n):
        a, b = path[i], path[i + 1]
        pa, pb = places[i], places[i + 1]
        if i > 0 and pa == pb and pa != _STAIRS_PLACE:
            # Turns on stair landings go unsaid: the flight itself says where to go.
            cat = turn_category(turns[i])
            if cat in ("left", "right", "around"):
                actions.append(Action("turn", turn=cat, obj=_landmark_near(plan, graph, objects, a, pa, _NEAR_TURN)))
        if pa != pb:
            if pa != _STAIRS_PLACE:
                # On a step through a door only the room being left is passed, before the door.
                add_pass(a, b, pa, 0.6)
            if pb == _STAIRS_PLACE:
                actions.append(Action("stairs", detail=stairs_direction(i + 1)))
            else:
                if pa != _STAIRS_PLACE and plan.rooms[pa].kind is not R.HALLWAY:
                    actions.append(Action("exit", room=pa))
                cat = turn_category(turns[i]) if i > 0 else ""
                side = cat.removeprefix("slight_") if cat.endswith(("left", "right")) else ""
                actions.append(Action("enter", turn=cat, room=pb, side=side, doorway=bool(graph.door[a] >= 0)))
        elif pa != _STAIRS_PLACE:
            if pa not in traversed and i + 1 < n and places[i + 2] == pa:
                # Two or more steps inside one room: the walker goes on through it.
                traversed.add(pa)
                actions.append(Action("traverse", room=pa))
            add_pass(a, b, pa, 1.05)
    stop = _stop_action(plan, graph, objects, path, places, float(step_heading[-1]))
    if stop.obj >= 0:
        # The stop's landmark is not also passed or turned at on the way.
        actions = [
            x if not (x.kind == "turn" and x.obj == stop.obj) else dataclasses.replace(x, obj=-1)
            for x in actions if not (x.kind == "pass" and x.obj == stop.obj)
        ]
    return actions + [stop]


def _stop_action(plan, graph, objects, path, places, final_heading: float) -> Action:
    goal = path[-1]
    d = int(graph.door[goal])
    direction = np.array([math.sin(math.radians(final_heading)), math.cos(math.radians(final_heading))])
    if d >= 0:
        ahead = plan.room_at(int(graph.floor[goal]), (graph.positions[goal, :2] + 0.6 * direction)[None])[0]
        door = plan.doors[d]
        room = int(ahead) if ahead in door.rooms else door.rooms[1]
        return Action("stop", detail="doorway", room=room)
    if places[-1] == _STAIRS_PLACE:
        if graph.flight[goal] >= 0:
            up = graph.positions[goal, 2] > graph.positions[path[-2], 2]
            return Action("stop", detail="on_stairs", side="up" if up else "down")
        dz = graph.positions[goal, 2] - graph.positions[path[-2], 2]
        if dz > 0.5:
            return Action("stop", detail="top")
        if dz < -0.5:
            return Action("stop", detail="bottom")
        return Action("stop", detail="room", room=int(graph.room[goal]))
    room = places[-1]
    obj = _landmark_near(plan, graph, objects, goal, room, _NEAR_GOAL)
    first_in_room = len(places) > 1 and places[-2] != room
    if obj < 0 and plan.rooms[room].kind is R.HALLWAY:
        # In a hallway people name the door they stop at, or the hallway's end.
        near = [(float(np.hypot(*(np.asarray(plan.doors[k].center) - graph.positions[goal, :2]))), k)
                for k in plan.doors_of(room)]
        near = [(dist, k) for dist, k in near if dist <= _NEAR_DOOR]
        if near:
            k = min(near)[1]
            return Action("stop", detail="outside", room=plan.doors[k].other(room))
        x0, y0, x1, y1 = plan.rooms[room].rect
        along = 0 if x1 - x0 >= y1 - y0 else 1
        same = np.flatnonzero((graph.room == room) & (graph.door < 0))
        coord = graph.positions[same, along]
        toward = direction[along]
        at_end = graph.positions[goal, along] == (coord.max() if toward > 0 else coord.min())
        if abs(toward) > 0.7 and at_end:
            return Action("stop", detail="end", room=room)
    if obj >= 0:
        rel = objects.position[obj, :2] - graph.positions[goal, :2]
        angle = abs(_wrap_deg(math.degrees(math.atan2(rel[0], rel[1])) - final_heading))
        return Action("stop", detail="front" if angle < _FACING_DEG else "object", obj=obj, room=room)
    return Action("stop", detail="entry" if first_in_room else "room", room=room)


class _Realizer:
    """Renders actions as text (internal helper of `realize`)."""

    def __init__(self, rng: np.random.Generator, plan: FloorPlan, graph: NavGraph, objects: ObjectSet):
        self.rng, self.plan, self.graph, self.objects = rng, plan, graph, objects
        self.named: set[int] = set()  # rooms already told apart once

    def pick(self, options) -> str:
        return options[int(self.rng.integers(len(options)))]

    def walk(self) -> str:
        return self.pick(WALK)

    def obj(self, o: int) -> str:
        return self.pick(OBJECT_NAMES[OBJECT_KINDS[self.objects.kind[o]].name])

    def room(self, r: int, side: str = "") -> str:
        """A name for room r, told apart from rooms of its type on its floor when people would."""
        room = self.plan.rooms[r]
        name = self.pick(ROOM_NAMES[room.kind])
        twins = [i for i, x in enumerate(self.plan.rooms) if x.kind is room.kind and x.floor == room.floor and i != r]
        if not twins or r in self.named or self.rng.random() >= 0.65:
            return name
        self.named.add(r)
        kinds_here = {int(k) for k in self.objects.kind[self.objects.in_room(r)]}
        kinds_there = {int(k) for t in twins for k in self.objects.kind[self.objects.in_room(t)]}
        own = sorted(k for k in kinds_here - kinds_there if OBJECT_KINDS[k].name not in _NOT_LANDMARKS)
        if own and (not side or self.rng.random() < 0.6):
            best = max(own, key=lambda k: OBJECT_KINDS[k].size)
            return ROOM_WITH.format(room=name, obj=self.pick(OBJECT_NAMES[OBJECT_KINDS[best].name]))
        if side:
            return self.pick(ROOM_SIDE).format(room=name, side=side)
        return name

    def turn(self, cat: str) -> str:
        if cat == "around":
            return self.pick(AROUND)
        if cat.startswith("slight_"):
            return self.pick(SLIGHT).format(d=cat.removeprefix("slight_"))
        if cat in SIDES:
            return self.pick(TURN).format(d=cat)
        return self.pick(STRAIGHT)

    def render(self, a: Action) -> str:
        if a.kind in ("orient", "turn"):
            if a.kind == "turn" and a.obj >= 0 and self.rng.random() < 0.4:
                return self.pick(TURN_AT).format(turn=self.turn(a.turn), obj=self.obj(a.obj))
            return self.turn(a.turn)
        if a.kind == "exit":
            return self.pick(EXIT).format(walk=self.walk(), room=self.room(a.room))
        if a.kind == "enter":
            room = self.room(a.room, a.side)
            if a.doorway and self.rng.random() < 0.5:
                return self.pick(ENTER_DOORWAY).format(walk=self.walk(), room=room)
            if a.turn and a.turn != "straight" and self.rng.random() < 0.75:
                return self.pick(ENTER_TURN).format(turn=self.turn(a.turn), walk=self.walk(), room=room)
            return self.pick(ENTER).format(walk=self.walk(), room=room)
        if a.kind == "traverse":
            hall = self.plan.rooms[a.room].kind is R.HALLWAY
            return self.pick(TRAVERSE_HALL if hall else TRAVERSE).format(walk=self.walk(), room=self.room(a.room))
        if a.kind == "stairs":
            table = {"up": STAIRS_UP, "down": STAIRS_DOWN, "to": STAIRS_TO}[a.detail]
            return self.pick(table).format(walk=self.walk())
        if a.kind == "pass":
            if self.rng.random() < 0.5:
                return self.pick(PASS_SIDE).format(walk=self.walk(), obj=self.obj(a.obj), side=a.side)
            return self.pick(PASS).format(walk=self.walk(), obj=self.obj(a.obj))
        return self.stop(a)

    def stop(self, a: Action) -> str:
        if a.detail == "doorway":
            return self.pick(STOP_DOORWAY).format(room=self.room(a.room))
        if a.detail == "on_stairs":
            return self.pick(STOP_ON_STAIRS).format(dir=a.side)
        if a.detail == "outside":
            return self.pick(STOP_OUTSIDE).format(room=self.room(a.room))
        if a.detail == "end":
            return self.pick(STOP_END).format(room=self.room(a.room))
        if a.detail == "top":
            return self.pick(STOP_TOP)
        if a.detail == "bottom":
            return self.pick(STOP_BOTTOM)
        if a.detail in ("front", "object"):
            if self.rng.random() < 0.75:
                table = STOP_FRONT if a.detail == "front" and self.rng.random() < 0.6 else STOP_OBJECT
                return self.pick(table).format(obj=self.obj(a.obj))
            return self.pick(STOP_ROOM).format(room=self.room(a.room))
        if a.detail == "entry" and self.rng.random() < 0.6:
            return self.pick(STOP_ENTRY).format(room=self.room(a.room))
        return self.pick(STOP_ROOM).format(room=self.room(a.room))


def realize(
    rng: np.random.Generator,
    plan: FloorPlan,
    graph: NavGraph,
    objects: ObjectSet,
    actions: list[Action],
    style: str,
) -> str:
    """One instruction for a route in `style` (one of STYLES).

    Raises:
      ValueError: an unknown style.
    """
    if style not in STYLES:
        raise ValueError(f"unknown instruction style {style!r}; valid: {', '.join(STYLES)}")
    r = _Realizer(rng, plan, graph, objects)
    body, stop = list(actions[:-1]), actions[-1]
    if style == "tail":
        marks = [i for i, a in enumerate(body) if a.kind in ("enter", "stairs")]
        if marks:
            body = body[marks[-2 if len(marks) > 1 and rng.random() < 0.5 else -1]:]
    drop = _DROP[style]
    kept = []
    for i, a in enumerate(body):
        last_enter = a.kind == "enter" and not any(b.kind == "enter" for b in body[i + 1:])
        if not last_enter and rng.random() < drop[a.kind]:
            continue
        if a.kind == "orient" and a.turn == "straight" and rng.random() < 0.5:
            continue
        kept.append(a)

    clauses: list[str] = []
    i = 0
    while i < len(kept):
        a = kept[i]
        nxt = kept[i + 1] if i + 1 < len(kept) else None
        walks_on = a.kind == "traverse" or (a.kind == "orient" and a.turn == "straight")
        if walks_on and nxt is not None and nxt.kind == "enter" and rng.random() < 0.3:
            motion = r.render(a)
            clauses.append(r.pick(UNTIL).format(clause=motion, room=r.room(nxt.room, nxt.side)))
            i += 2
            continue
        if a.kind == "enter" and rng.random() < 0.2:
            follow = nxt if nxt is not None and nxt.kind in ("turn", "pass") else None
            if follow is not None or nxt is None:
                clause = r.render(follow) if follow is not None else r.stop(stop)
                clauses.append(r.pick(ONCE).format(room=r.room(a.room), clause=clause))
                i += 2 if follow is not None else 1
                if follow is None:
                    return _join(rng, clauses)
                continue
        clauses.append(r.render(a))
        i += 1
    last = kept[-1] if kept else None
    if last is not None and last.kind == "enter" and stop.detail in ("room", "entry") and rng.random() < 0.15:
        clauses.append(r.pick(STOP_GENERIC))
    else:
        clauses.append(r.stop(stop))
    return _join(rng, clauses)


def _join(rng: np.random.Generator, clauses: list[str]) -> str:
    """Groups clauses into sentences of one to three, joined by varied connectors."""
    sentences: list[str] = []
    i = 0
    while i < len(clauses):
        size = int(rng.choice([1, 2, 3], p=[0.3, 0.45, 0.25]))
        group = clauses[i:i + size]
        text = group[0]
        for clause in group[1:]:
            text += CONNECTORS[int(rng.integers(len(CONNECTORS)))] + clause
        sentences.append(text[0].upper() + text[1:] + ".")
        i += size
    return " ".join(sentences)


def describe(
    rng: np.random.Generator,
    plan: FloorPlan,
    graph: NavGraph,
    objects: ObjectSet,
    path: list[int],
    heading: float,
    count: int = 3,
) -> list[str]:
    """`count` instructions for one path, each in a style drawn from STYLE_WEIGHTS."""
    actions = analyze_route(plan, graph, objects, path, heading)
    styles = rng.choice(len(STYLES), size=count, p=np.asarray(STYLE_WEIGHTS))
    return [realize(rng, plan, graph, objects, actions, STYLES[int(s)]) for s in styles]
