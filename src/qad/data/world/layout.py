"""Houses of the built-in world: floor plans, viewpoints, navigable edges, furniture and what each view sees.

A floor is a rectangle cut into rooms (often along a hallway); rooms that share a wall may have a door,
and every door has a viewpoint in its opening. Two-floor houses have a staircase annex with three
viewpoints (foot, middle, top). Line of sight: within a room, or through a door opening.
Coordinates are metres, z up; a floor is ``FLOOR_HEIGHT`` above the one below.
"""

from __future__ import annotations

import math
import string
from dataclasses import dataclass, field
from typing import cast

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from ..geometry import NUM_VIEWS, heading_elevation, view_angles, view_index
from ..objects import IMAGE_H, IMAGE_W
from . import vocab

FLOOR_HEIGHT = 3.0
CAMERA_HEIGHT = 1.5
GRID_STEP = 2.2  # viewpoint spacing inside rooms
WALL_MARGIN = 0.7  # viewpoints keep this far from walls
MIN_ROOM_SIDE = 2.2
BOX_RANGE = 2.6  # objects within this distance of a camera are boxed
FOCAL = (IMAGE_H / 2) / math.tan(math.radians(30.0))  # 60 degree vertical field of view
STAIR_LENGTH, STAIR_WIDTH = 4.0, 1.6
STAIRS = "staircase"
ID_CHARS = string.ascii_letters + string.digits


@dataclass
class Room:
    rid: int
    floor: int  # -1: the staircase, which spans both floors
    kind: str
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def area(self) -> float:
        return (self.x1 - self.x0) * (self.y1 - self.y0)

    @property
    def centre(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])


@dataclass
class Door:
    """An opening in the wall between rooms ``a`` and ``b`` on ``floor``: the wall is ``x = c``
    (``axis`` 0) or ``y = c`` (``axis`` 1), open over ``[lo, hi]`` along it."""

    a: int
    b: int
    floor: int
    axis: int
    c: float
    lo: float
    hi: float

    @property
    def centre(self) -> np.ndarray:
        mid = (self.lo + self.hi) / 2
        return np.array([self.c, mid]) if self.axis == 0 else np.array([mid, self.c])


@dataclass
class Thing:
    """A piece of furniture: centre ``pos`` (x, y, z), ``size`` (width, height), the rooms it is in,
    and where it was put relative to another thing (``anchor`` index, ``relation`` from ObjectSpec.place)."""

    oid: int
    name: str
    rooms: tuple[int, ...]
    level: float
    pos: np.ndarray
    size: tuple[float, float]
    anchor: int | None = None
    relation: str | None = None


# a House field that build_house fills in before any read (None until then)
_UNSET = cast(np.ndarray, None)


@dataclass
class House:
    """One scan. Per viewpoint: ``pos [N, 3]``, ``region [N]`` (its room), ``rooms_of`` (the rooms it
    sees into fully: two for a doorway), ``level [N]`` (floor; 0.5 mid-stairs), ``included [N]``,
    ``height [N]``, ``yaw [N]``. ``edges`` are index pairs (i < j)."""

    scan: str
    floors: int
    rooms: list[Room]
    doors: list[Door]
    vp_ids: list[str] = field(default_factory=list)
    pos: np.ndarray = _UNSET
    region: np.ndarray = _UNSET
    rooms_of: list[tuple[int, ...]] = field(default_factory=list)
    level: np.ndarray = _UNSET
    included: np.ndarray = _UNSET
    height: np.ndarray = _UNSET
    yaw: np.ndarray = _UNSET
    edges: set = field(default_factory=set)
    things: list[Thing] = field(default_factory=list)

    def doors_between(self, a: int, b: int) -> list[Door]:
        return [d for d in self.doors if {d.a, d.b} == {a, b}]


def random_id(rng: np.random.Generator, length: int = 11) -> str:
    return "".join(ID_CHARS[k] for k in rng.integers(0, len(ID_CHARS), length))


def viewpoint_id(rng: np.random.Generator) -> str:
    return bytes(rng.integers(0, 256, 16, dtype=np.uint8)).hex()


# ---------------------------------------------------------------------------------------------- floor plans
def _split(rect, frac, axis):
    x0, y0, x1, y1 = rect
    if axis == 0:
        cut = x0 + frac * (x1 - x0)
        return (x0, y0, cut, y1), (cut, y0, x1, y1)
    cut = y0 + frac * (y1 - y0)
    return (x0, y0, x1, cut), (x0, cut, x1, y1)


def _partition(rng, rect, n: int) -> list[tuple]:
    """Cut ``rect`` into up to ``n`` rectangles, splitting the largest along its longer side."""
    rects = [rect]
    while len(rects) < n:
        order = sorted(range(len(rects)), key=lambda k: -(rects[k][2] - rects[k][0]) * (rects[k][3] - rects[k][1]))
        for k in order:
            x0, y0, x1, y1 = rects[k]
            axis = 0 if (x1 - x0) >= (y1 - y0) else 1
            if max(x1 - x0, y1 - y0) >= 2 * MIN_ROOM_SIDE + 0.2:
                rects[k : k + 1] = list(_split(rects[k], rng.uniform(0.35, 0.65), axis))
                break
        else:
            break
    return rects


def _floor_plan(rng, width: float, depth: float, n_rooms: int) -> tuple[list[tuple], int | None]:
    """Room rectangles of one floor and the index of its hallway (None for an open plan)."""
    if rng.random() < 0.25:
        return _partition(rng, (0.0, 0.0, width, depth), n_rooms), None
    corridor = rng.uniform(1.5, 2.0)
    cy = rng.uniform(0.35, 0.65) * depth
    x_start, x_end, rects = 0.0, width, []
    if rng.random() < 0.5 and n_rooms >= 6:  # a full-depth room closes one end of the hallway
        end = rng.uniform(3.5, 5.0)
        if rng.random() < 0.5:
            rects += _partition(rng, (0.0, 0.0, end, depth), 1 + int(rng.random() < 0.4))
            x_start = end
        else:
            rects += _partition(rng, (width - end, 0.0, width, depth), 1 + int(rng.random() < 0.4))
            x_end = width - end
    hall = (x_start, cy - corridor / 2, x_end, cy + corridor / 2)
    sides = [(x_start, 0.0, x_end, hall[1]), (x_start, hall[3], x_end, depth)]
    left = max(2, n_rooms - 1 - len(rects))
    first = max(1, int(round(left * (sides[0][3] - sides[0][1]) / (depth - corridor))))
    for side, k in zip(sides, (first, max(1, left - first))):
        rects += _partition(rng, side, k)
    rects.append(hall)
    return rects, len(rects) - 1


def _room_kinds(rng, rects, hall: int | None, floor: int, floors: int) -> list[str]:
    base, extra = (
        (vocab.SINGLE_FLOOR, vocab.SINGLE_EXTRA)
        if floors == 1
        else (vocab.GROUND_FLOOR, vocab.GROUND_EXTRA)
        if floor == 0
        else (vocab.UPPER_FLOOR, vocab.UPPER_EXTRA)
    )
    n = len(rects) - (hall is not None)
    kinds = list(base[:n]) + [str(k) for k in rng.choice(extra, size=max(0, n - len(base)))]
    rank = {k: i for i, k in enumerate(vocab.ROOM_SIZE_ORDER)}
    kinds.sort(key=lambda k: rank[k] + rng.uniform(-1.6, 1.6))
    rooms = [k for k in range(len(rects)) if k != hall]
    rooms.sort(key=lambda k: -(rects[k][2] - rects[k][0]) * (rects[k][3] - rects[k][1]))
    out = ["hallway"] * len(rects)
    for k, kind in zip(rooms, kinds):
        area = (rects[k][2] - rects[k][0]) * (rects[k][3] - rects[k][1])
        out[k] = kind if area < 14 or kind not in vocab.SMALL_ROOMS else "bedroom"
    return out


def _shared_wall(r: Room, s: Room, eps: float = 1e-6):
    """(axis, c, lo, hi) of the wall ``r`` and ``s`` share, or None when they share less than 1.1 m."""
    for axis, (a0, a1, b0, b1, lo0, hi0, lo1, hi1) in enumerate(
        ((r.x0, r.x1, s.x0, s.x1, r.y0, r.y1, s.y0, s.y1), (r.y0, r.y1, s.y0, s.y1, r.x0, r.x1, s.x0, s.x1))
    ):
        for c in (a1,) if abs(a1 - b0) < eps else (a0,) if abs(a0 - b1) < eps else ():
            lo, hi = max(lo0, lo1), min(hi0, hi1)
            if hi - lo >= 1.1:
                return axis, c, lo, hi
    return None


def _place_door(rng, a: Room, b: Room, wall, floor: int) -> Door:
    axis, c, lo, hi = wall
    open_plan = {a.kind, b.kind} <= {"living room", "dining room", "kitchen", "family room", "hallway"}
    width = rng.uniform(0.9, 1.2)
    if open_plan and rng.random() < 0.5:
        width = max(width, min(hi - lo - 0.4, rng.uniform(1.5, 3.0)))
    width = min(width, hi - lo - 0.2)
    mid = rng.uniform(lo + 0.1 + width / 2, hi - 0.1 - width / 2)
    return Door(a.rid, b.rid, floor, axis, c, mid - width / 2, mid + width / 2)


def _doors(rng, rooms: list[Room], floor: int) -> list[Door]:
    """A spanning tree of doors over the floor's rooms (closets and bathrooms kept as leaves where they
    can be), plus some extra doors that make loops."""
    walls = {}
    for i, r in enumerate(rooms):
        for j in range(i + 1, len(rooms)):
            wall = _shared_wall(r, rooms[j])
            if wall is not None:
                walls[i, j] = wall
    n = len(rooms)
    weights = np.zeros((n, n))
    for i, j in walls:
        kinds = {rooms[i].kind, rooms[j].kind}
        weights[i, j] = 1.0 + rng.random() + 3.0 * bool(kinds & vocab.LEAF_ROOMS) - 0.8 * ("hallway" in kinds)
    tree = minimum_spanning_tree(csr_matrix(weights)).toarray() > 0
    doors = []
    for (i, j), wall in sorted(walls.items()):
        kinds = {rooms[i].kind, rooms[j].kind}
        extra = 0.0 if kinds & vocab.LEAF_ROOMS else 0.5 if "hallway" in kinds else 0.25
        if tree[i, j] or tree[j, i] or rng.random() < extra:
            doors.append(_place_door(rng, rooms[i], rooms[j], wall, floor))
    return doors


def _staircase(rng, rooms: list[Room], width: float, depth: float, next_rid: int):
    """A staircase annex outside the north or south wall whose foot opens into a ground-floor room and
    whose top opens into a first-floor room; None when no placement fits."""
    for _ in range(60):
        north = rng.random() < 0.5
        flip = rng.random() < 0.5
        sx = rng.uniform(0.0, width - STAIR_LENGTH)
        wall_y = depth if north else 0.0
        y0, y1 = (depth, depth + STAIR_WIDTH) if north else (-STAIR_WIDTH, 0.0)
        ends = [(sx + 0.15, sx + 1.15), (sx + STAIR_LENGTH - 1.15, sx + STAIR_LENGTH - 0.15)]
        if flip:
            ends.reverse()
        found = []
        for floor, (lo, hi) in enumerate(ends):
            for r in rooms:
                on_wall = abs((r.y1 if north else r.y0) - wall_y) < 1e-6
                if (
                    r.floor == floor
                    and on_wall
                    and r.kind not in vocab.LEAF_ROOMS
                    and r.x0 + 0.05 <= lo
                    and hi <= r.x1 - 0.05
                ):
                    found.append(r)
                    break
        if len(found) == 2:
            stairs = Room(next_rid, -1, STAIRS, sx, y0, sx + STAIR_LENGTH, y1)
            doors = [Door(stairs.rid, found[f].rid, f, 1, wall_y, *ends[f]) for f in (0, 1)]
            return stairs, doors, flip
    return None


# ---------------------------------------------------------------------------------------------- viewpoints
def _room_grid(rng, room: Room):
    """Jittered grid positions ``[K, 2]`` over a room and their integer grid cells ``[K, 2]``."""
    axes = []
    for lo, hi in ((room.x0, room.x1), (room.y0, room.y1)):
        usable = hi - lo - 2 * WALL_MARGIN
        k = 1 if usable < 1.0 else int(round(usable / GRID_STEP)) + 1
        axes.append(np.array([(lo + hi) / 2]) if k == 1 else np.linspace(lo + WALL_MARGIN, hi - WALL_MARGIN, k))
    gx, gy = np.meshgrid(np.arange(len(axes[0])), np.arange(len(axes[1])), indexing="ij")
    cells = np.stack([gx.ravel(), gy.ravel()], 1)
    xy = np.stack([axes[0][cells[:, 0]], axes[1][cells[:, 1]]], 1)
    return xy + rng.uniform(-0.25, 0.25, xy.shape), cells


def crosses_door(p: np.ndarray, q: np.ndarray, door: Door) -> np.ndarray:
    """Whether segments ``p [K, 2] -> q [K, 2]`` pass through the door opening: ``[K]`` bool."""
    a, b = p[:, door.axis] - door.c, q[:, door.axis] - door.c
    other = 1 - door.axis
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(a != b, a / (a - b), 0.0)
    at = p[:, other] + t * (q[:, other] - p[:, other])
    on_line = (a * b <= 0) & (np.abs(a - b) > 1e-9)
    return on_line & (at >= door.lo + 0.05) & (at <= door.hi - 0.05)


def line_of_sight(house: House, p, p_rooms, p_level, q, q_rooms, q_level) -> np.ndarray:
    """Line of sight from point ``p [2]`` (in ``p_rooms``, at ``p_level``) to points ``q [K, 2]`` with
    rooms ``q_rooms`` (K tuples) and levels ``q_level [K]``: within a room, or through one door: ``[K]``."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(q), dtype=bool)
    for k, rooms in enumerate(q_rooms):
        if set(rooms) & set(p_rooms):
            out[k] = True
    for door in house.doors:
        if abs(p_level - door.floor) > 0.5 or not ({door.a, door.b} & set(p_rooms)):
            continue
        far = door.b if door.a in p_rooms else door.a
        cand = np.array(
            [far in rooms and not out[k] and abs(q_level[k] - door.floor) <= 0.5 for k, rooms in enumerate(q_rooms)]
        )
        if cand.any():
            idx = np.flatnonzero(cand)
            out[idx] |= crosses_door(np.repeat(np.asarray(p, dtype=np.float64)[None, :2], len(idx), 0), q[idx], door)
    return out


def _add_viewpoints(rng, house: House, stair_flip: bool | None) -> None:
    pos, region, rooms_of, level, edges = [], [], [], [], set()

    def add(xy, z_floor, room, rooms, lvl, extra_z=0.0):
        pos.append([xy[0], xy[1], z_floor + extra_z])
        region.append(room)
        rooms_of.append(rooms)
        level.append(lvl)
        return len(pos) - 1

    by_room: dict[int, list[int]] = {}
    for room in house.rooms:
        if room.kind == STAIRS:
            xs = np.array([room.x0 + 0.6, room.x0 + STAIR_LENGTH / 2, room.x1 - 0.6])
            if stair_flip:
                xs = xs[::-1]
            y = (room.y0 + room.y1) / 2
            ids = [add((x, y), FLOOR_HEIGHT * k / 2, room.rid, (room.rid,), k / 2) for k, x in enumerate(xs)]
            edges |= {(ids[0], ids[1]), (ids[1], ids[2])}
            by_room[room.rid] = ids
            continue
        xy, cells = _room_grid(rng, room)
        ids = [add(p, FLOOR_HEIGHT * room.floor, room.rid, (room.rid,), room.floor) for p in xy]
        by_room[room.rid] = ids
        cell_of = {tuple(c): i for c, i in zip(cells.tolist(), ids)}
        for (cx, cy), i in cell_of.items():
            for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
                j = cell_of.get((cx + dx, cy + dy))
                if j is not None and (dx == 0 or dy == 0 or rng.random() < 0.6):
                    edges.add((i, j))
    for door in house.doors:
        ra, rb = house.rooms[door.a], house.rooms[door.b]
        home = ra if ra.kind == STAIRS or (rb.kind != STAIRS and ra.area <= rb.area) else rb
        d = add(door.centre, FLOOR_HEIGHT * door.floor, home.rid, (door.a, door.b), door.floor)
        for rid in (door.a, door.b):
            near = [i for i in by_room[rid] if abs(level[i] - door.floor) < 0.5]
            gap = sorted((float(np.hypot(*(np.array(pos[i][:2]) - door.centre))), i) for i in near)
            picks = [i for dist, i in gap[:2] if dist <= 3.2] or [gap[0][1]]
            edges |= {(min(i, d), max(i, d)) for i in picks}
    n = len(pos)
    house.pos = np.asarray(pos, dtype=np.float64)
    house.height = CAMERA_HEIGHT + rng.uniform(-0.06, 0.08, n)
    house.pos[:, 2] += house.height
    house.region = np.asarray(region, dtype=np.int64)
    house.rooms_of = rooms_of
    house.level = np.asarray(level, dtype=np.float64)
    house.included = np.ones(n, dtype=bool)
    house.yaw = rng.uniform(0.0, 2 * math.pi, n)
    house.edges = edges
    house.vp_ids = [viewpoint_id(rng) for _ in range(n)]


def _add_excluded(rng, house: House, width: float) -> None:
    """One or two viewpoints out on a patio beyond the east wall, linked to the house but not ``included``."""
    ground = np.flatnonzero((house.level == 0) & (house.pos[:, 0] > width - 2.0))
    for _ in range(int(rng.integers(1, 3)) if len(ground) else 0):
        anchor = int(rng.choice(ground))
        xy = np.array([width + rng.uniform(1.0, 2.0), house.pos[anchor, 1] + rng.uniform(-1.0, 1.0)])
        z = house.pos[anchor, 2] + rng.uniform(-0.05, 0.05)
        house.pos = np.vstack([house.pos, [xy[0], xy[1], z]])
        house.region = np.append(house.region, -1)
        house.rooms_of.append(())
        house.level = np.append(house.level, 0.0)
        house.included = np.append(house.included, False)
        house.height = np.append(house.height, CAMERA_HEIGHT)
        house.yaw = np.append(house.yaw, rng.uniform(0, 2 * math.pi))
        house.vp_ids.append(viewpoint_id(rng))
        house.edges.add((anchor, len(house.pos) - 1))


# ---------------------------------------------------------------------------------------------- furniture
def _wall_spot(rng, room: Room, width: float, sides=(0, 1, 2, 3)):
    """A point 0.25 m inside a wall (side 0..3 = west, east, south, north) and the wall's tangent."""
    side = int(rng.choice(sides))
    if side < 2:
        lo, hi, x = room.y0, room.y1, (room.x0 + 0.25 if side == 0 else room.x1 - 0.25)
        t = rng.uniform(lo + min(width / 2 + 0.1, (hi - lo) / 2), hi - min(width / 2 + 0.1, (hi - lo) / 2))
        return np.array([x, t]), np.array([0.0, 1.0])
    lo, hi, y = room.x0, room.x1, (room.y0 + 0.25 if side == 2 else room.y1 - 0.25)
    t = rng.uniform(lo + min(width / 2 + 0.1, (hi - lo) / 2), hi - min(width / 2 + 0.1, (hi - lo) / 2))
    return np.array([t, y]), np.array([1.0, 0.0])


def _outer_sides(room: Room, width: float, depth: float) -> list[int]:
    return [
        s
        for s, on in enumerate((room.x0 <= 1e-6, room.x1 >= width - 1e-6, room.y0 <= 1e-6, room.y1 >= depth - 1e-6))
        if on
    ]


def _furnish(rng, house: House, room: Room, width: float, depth: float) -> None:
    z0 = FLOOR_HEIGHT * max(room.floor, 0)
    lvl = 0.5 if room.kind == STAIRS else float(room.floor)
    placed: dict[str, tuple[int, np.ndarray]] = {}  # first thing of each name -> (index, wall tangent)
    specs = list(vocab.ROOM_OBJECTS[room.kind])
    outer = _outer_sides(room, width, depth) if room.kind != STAIRS else []
    if outer:
        specs += [vocab.WINDOW, vocab.CURTAIN]
    if room.kind != STAIRS:
        specs += list(vocab.COMMON_OBJECTS)
    lo = np.array([room.x0 + 0.1, room.y0 + 0.1])
    hi = np.array([room.x1 - 0.1, room.y1 - 0.1])
    for spec in specs:
        if rng.random() >= spec.prob:
            continue
        for k in range(int(rng.integers(spec.count[0], spec.count[1] + 1))):
            anchor = placed.get(spec.anchor) if spec.anchor else None
            relation = spec.place if anchor is not None else None
            tangent = np.array([1.0, 0.0])
            if anchor is not None:
                base = house.things[anchor[0]]
                tangent = anchor[1]
                xy = base.pos[:2].copy()
                if relation == "on":
                    xy += tangent * rng.uniform(-0.3, 0.3) * base.size[0]
                elif relation == "beside":
                    sign = 1 if k % 2 == 0 else -1
                    xy += tangent * sign * (base.size[0] / 2 + spec.size[0] / 2 + 0.1 + 0.6 * (k // 2))
                elif relation == "front":
                    normal = room.centre - xy
                    xy += normal / max(np.linalg.norm(normal), 1e-6) * 0.9
            elif spec.place == "wall" or spec.anchor:
                xy, tangent = _wall_spot(rng, room, spec.size[0], outer if spec.name == "window" else (0, 1, 2, 3))
            elif spec.place == "corner":
                xy = np.array(
                    [
                        room.x0 + 0.4 if rng.random() < 0.5 else room.x1 - 0.4,
                        room.y0 + 0.4 if rng.random() < 0.5 else room.y1 - 0.4,
                    ]
                )
            else:  # center, ceiling
                xy = room.centre + rng.uniform(-0.3, 0.3, 2)
            xy = np.clip(xy, lo, hi)
            thing = Thing(
                len(house.things),
                spec.name,
                (room.rid,),
                lvl,
                np.array([xy[0], xy[1], z0 + spec.z]),
                spec.size,
                anchor[0] if anchor else None,
                relation,
            )
            house.things.append(thing)
            placed.setdefault(spec.name, (thing.oid, tangent))


def _furnish_doors_and_stairs(house: House) -> None:
    for door in house.doors:
        c = door.centre
        z = FLOOR_HEIGHT * door.floor + vocab.DOORWAY_SIZE[1] / 2
        house.things.append(
            Thing(
                len(house.things),
                "doorway",
                (door.a, door.b),
                float(door.floor),
                np.array([c[0], c[1], z]),
                vocab.DOORWAY_SIZE,
            )
        )
    for room in house.rooms:
        if room.kind == STAIRS:
            for frac, z in ((0.3, 0.75), (0.7, 2.25)):
                x = room.x0 + frac * (room.x1 - room.x0)
                house.things.append(
                    Thing(
                        len(house.things),
                        "stair",
                        (room.rid,),
                        0.5,
                        np.array([x, (room.y0 + room.y1) / 2, z]),
                        vocab.STAIR_SIZE,
                    )
                )


# ---------------------------------------------------------------------------------------------- assembly
def make_house(rng: np.random.Generator) -> House:
    """A random house: 1-2 floors of 6-12 rooms, viewpoints, edges, furniture."""
    scan = random_id(rng)
    floors = 2 if rng.random() < 0.5 else 1
    n_rooms = [int(rng.integers(6, 13)) for _ in range(floors)]
    area = max(n_rooms) * rng.uniform(15.0, 20.0)
    aspect = rng.uniform(1.2, 1.8)
    depth = math.sqrt(area / aspect)
    width = aspect * depth
    for _ in range(20):
        rooms: list[Room] = []
        doors: list[Door] = []
        for floor in range(floors):
            rects, hall = _floor_plan(rng, width, depth, n_rooms[floor])
            kinds = _room_kinds(rng, rects, hall, floor, floors)
            floor_rooms = [Room(len(rooms) + k, floor, kind, *rect) for k, (rect, kind) in enumerate(zip(rects, kinds))]
            rooms += floor_rooms
            doors += _doors(rng, floor_rooms, floor)
        flip = None
        if floors == 2:
            stairs = _staircase(rng, rooms, width, depth, len(rooms))
            if stairs is None:
                continue
            room, stair_doors, flip = stairs
            rooms.append(room)
            doors += stair_doors
        break
    else:
        raise RuntimeError("could not fit a staircase")  # 20 floor plans without one fitting: a generator bug
    house = House(scan, floors, rooms, doors)
    _add_viewpoints(rng, house, flip)
    for room in rooms:
        _furnish(rng, house, room, width, depth)
    _furnish_doors_and_stairs(house)
    _add_excluded(rng, house, width)
    return house


def visibility(house: House) -> np.ndarray:
    """Line of sight between all viewpoints ``[N, N]`` (False on the diagonal and for excluded ones)."""
    n = len(house.pos)
    vis = np.zeros((n, n), dtype=bool)
    for i in range(n):
        if house.rooms_of[i]:
            vis[i] = line_of_sight(
                house,
                house.pos[i, :2],
                house.rooms_of[i],
                house.level[i],
                house.pos[:, :2],
                house.rooms_of,
                house.level,
            )
    for i, j in house.edges:
        vis[i, j] = vis[j, i] = True
    np.fill_diagonal(vis, False)
    return vis


def connectivity_records(house: House, visible: np.ndarray) -> list[dict]:
    """The simulator's connectivity JSON records (pose: 4x4 row-major camera-to-world, z up)."""
    n = len(house.pos)
    unobstructed = np.zeros((n, n), dtype=bool)
    for i, j in house.edges:
        unobstructed[i, j] = unobstructed[j, i] = True
    records = []
    for i in range(n):
        s, c = math.sin(house.yaw[i]), math.cos(house.yaw[i])
        x, y, z = (round(float(v), 5) for v in house.pos[i])
        # columns: camera right (cos, -sin, 0), down (0, 0, -1), forward (sin, cos, 0), position
        pose = [round(c, 6), 0, round(s, 6), x, round(-s, 6), 0, round(c, 6), y, 0, -1, 0, z, 0, 0, 0, 1]
        records.append(
            {
                "image_id": house.vp_ids[i],
                "pose": pose,
                "included": bool(house.included[i]),
                "visible": visible[i].tolist(),
                "unobstructed": unobstructed[i].tolist(),
                "height": round(float(house.height[i]), 5),
            }
        )
    return records


_VIEW_H, _VIEW_E = view_angles(np.arange(NUM_VIEWS))
_FWD = np.stack([np.sin(_VIEW_H) * np.cos(_VIEW_E), np.cos(_VIEW_H) * np.cos(_VIEW_E), np.sin(_VIEW_E)], 1)
_RIGHT = np.stack([np.cos(_VIEW_H), -np.sin(_VIEW_H), np.zeros(NUM_VIEWS)], 1)
_UP = np.cross(_RIGHT, _FWD)


def project_boxes(
    camera: np.ndarray, centres: np.ndarray, sizes: np.ndarray
) -> list[tuple[list[int], list[list[int]]]]:
    """Boxes of upright objects (``centres [O, 3]``, ``sizes [O, 2]`` width, height) in the 36 views of a
    camera at ``camera [3]``: per object (views, [[x, y, w, h]]) in 640x480 pixels. The view facing the
    object's centre always has a box (clipped to the image edge if need be)."""
    rel = centres - camera
    heading, elevation = heading_elevation(rel)
    perp = np.stack([np.cos(heading), -np.sin(heading), np.zeros(len(rel))], 1)
    signs = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], dtype=np.float64)
    corners = (
        rel[:, None, :]
        + signs[None, :, 0, None] * perp[:, None, :] * sizes[:, None, 0, None] / 2
        + signs[None, :, 1, None] * np.array([0, 0, 1.0]) * sizes[:, None, 1, None] / 2
    )  # [O, 4, 3]
    depth = np.maximum(np.einsum("okd,vd->ovk", corners, _FWD), 0.05)  # [O, 36, 4]
    px = IMAGE_W / 2 + FOCAL * np.einsum("okd,vd->ovk", corners, _RIGHT) / depth
    py = IMAGE_H / 2 - FOCAL * np.einsum("okd,vd->ovk", corners, _UP) / depth
    centre_depth = rel @ _FWD.T  # [O, 36]
    x0 = np.clip(px.min(-1), 0, IMAGE_W - 1)
    x1 = np.clip(px.max(-1), 1, IMAGE_W)
    y0 = np.clip(py.min(-1), 0, IMAGE_H - 1)
    y1 = np.clip(py.max(-1), 1, IMAGE_H)
    seen = (centre_depth > 0.1) & (px.max(-1) > 0) & (px.min(-1) < IMAGE_W) & (py.max(-1) > 0) & (py.min(-1) < IMAGE_H)
    facing = np.atleast_1d(view_index(heading, elevation))
    out = []
    for o in range(len(rel)):
        views = sorted(set(np.flatnonzero(seen[o]).tolist()) | {int(facing[o])})
        boxes = []
        for v in views:
            bx0, by0 = int(round(x0[o, v])), int(round(y0[o, v]))
            bx1, by1 = max(int(round(x1[o, v])), bx0 + 1), max(int(round(y1[o, v])), by0 + 1)
            boxes.append([bx0, by0, bx1 - bx0, by1 - by0])
        out.append((views, boxes))
    return out


def viewpoint_boxes(house: House) -> dict[int, dict[str, dict]]:
    """REVERIE BBox content of every included viewpoint: ``{i: {objId: {name, visible_pos, bbox2d}}}``."""
    centres = np.array([t.pos for t in house.things])
    sizes = np.array([t.size for t in house.things], dtype=np.float64)
    t_rooms = [t.rooms for t in house.things]
    t_level = np.array([t.level for t in house.things])
    out = {}
    for i in np.flatnonzero(house.included):
        near = np.linalg.norm(centres - house.pos[i], axis=1) <= BOX_RANGE
        idx = np.flatnonzero(near)
        sight = line_of_sight(
            house,
            house.pos[i, :2],
            house.rooms_of[i],
            house.level[i],
            centres[idx, :2],
            [t_rooms[k] for k in idx],
            t_level[idx],
        )
        idx = idx[sight]
        objs = {}
        for k, (views, boxes) in zip(idx, project_boxes(house.pos[i], centres[idx], sizes[idx])):
            thing = house.things[k]
            objs[str(thing.oid)] = {"name": thing.name, "visible_pos": views, "bbox2d": boxes}
        out[int(i)] = objs
    return out
