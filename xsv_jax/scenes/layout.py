"""Procedural room layouts: connected axis-aligned rooms with doorways, and the objects in them.

Scene coordinates (before the first camera becomes the world frame): OpenCV-like axes with y
down, the floor of every room at y = 0 and ceilings at y < 0; rooms are axis-aligned boxes.
Room ``k + 1`` shares a wall with room ``k`` (on its +z, +x or -x side) and a doorway (a
rectangular opening from the floor up) joins them. Each room keeps a band of width
``Room.band`` along its walls for objects; the rest of the room (its ``free zone``) and a
corridor in front of each doorway hold no object, so cameras may move there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Room", "Door", "Box", "Sphere", "Cylinder", "Panel", "Layout", "generate_layout"]

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Room:
    """An axis-aligned room: ``lo`` (x, ceiling y, z) to ``hi`` (x, floor y = 0, z); ``band``:
    width of the strip along the walls where objects stand."""

    lo: Vec3
    hi: Vec3
    band: float

    def free_zone(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) [2] each: the (x, z) rectangle of the room that holds no object."""
        pad = self.band + 0.15
        return (np.array([self.lo[0] + pad, self.lo[2] + pad]), np.array([self.hi[0] - pad, self.hi[2] - pad]))


@dataclass(frozen=True)
class Door:
    """A doorway from room ``rooms[0]`` to ``rooms[1]`` in the wall plane ``x_axis = coord``.

    ``axis`` is 0 (x) or 2 (z), ``sign`` (+1 or -1) the direction along it from the first room
    to the second, ``lo`` / ``hi`` the opening (its extent along ``axis`` is the plane itself).
    """

    rooms: tuple[int, int]
    axis: int
    sign: int
    coord: float
    lo: Vec3
    hi: Vec3

    @property
    def lateral(self) -> int:
        """The horizontal axis along the wall (2 for a wall normal to x, 0 for one normal to z)."""
        return 2 - self.axis

    @property
    def center(self) -> np.ndarray:
        """Centre of the opening on the floor, [3]."""
        c = (np.array(self.lo) + np.array(self.hi)) / 2
        c[1] = 0.0
        return c


@dataclass(frozen=True)
class Box:
    """An axis-aligned box from ``lo`` to ``hi`` (a thin one is a table top or a shelf)."""

    lo: Vec3
    hi: Vec3


@dataclass(frozen=True)
class Sphere:
    center: Vec3
    radius: float


@dataclass(frozen=True)
class Cylinder:
    """A vertical capped cylinder: axis through (x, z) = ``center_xz``, from ``y_lo`` to ``y_hi``."""

    center_xz: tuple[float, float]
    radius: float
    y_lo: float
    y_hi: float


@dataclass(frozen=True)
class Panel:
    """A zero-thickness two-sided rectangle (a painting) in the plane ``axis`` = ``lo[axis]``."""

    axis: int
    lo: Vec3
    hi: Vec3


@dataclass(frozen=True)
class Layout:
    """Rooms, the doors between consecutive rooms (``doors[k]`` joins rooms k and k + 1), and
    objects (boxes, spheres, cylinders, panels) with the room each stands in."""

    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]
    objects: tuple[Box | Sphere | Cylinder | Panel, ...]
    object_rooms: tuple[int, ...]


# ----------------------------------------------------------------------------- generation


def _overlap(lo_a, hi_a, lo_b, hi_b, gap: float = 0.0) -> bool:
    """Whether two boxes (any dimension) overlap with positive volume after padding by ``gap``."""
    return bool(np.all(np.asarray(lo_a) - gap < np.asarray(hi_b)) and np.all(np.asarray(lo_b) - gap < np.asarray(hi_a)))


def _rooms_and_doors(rng: np.random.Generator, num_rooms: int):
    """Room boxes chained by doors; ``None`` if the draw does not fit (the caller draws again)."""
    width, depth, height = rng.uniform(4.0, 7.0), rng.uniform(4.5, 8.0), rng.uniform(2.6, 3.4)
    rooms = [Room((-width / 2, -height, 0.0), (width / 2, 0.0, depth), min(1.1, 0.22 * min(width, depth)))]
    doors = []
    for k in range(1, num_rooms):
        prev = rooms[-1]
        direction = int(rng.integers(3))  # 0: +z, 1: +x, 2: -x
        width, depth, height = rng.uniform(4.0, 7.0), rng.uniform(4.5, 8.0), rng.uniform(2.6, 3.4)
        if direction == 0:
            cx = (prev.lo[0] + prev.hi[0]) / 2 + rng.uniform(-0.25, 0.25) * min(width, prev.hi[0] - prev.lo[0])
            lo, hi = (cx - width / 2, -height, prev.hi[2]), (cx + width / 2, 0.0, prev.hi[2] + depth)
            axis, sign, coord = 2, 1, prev.hi[2]
        else:
            cz = (prev.lo[2] + prev.hi[2]) / 2 + rng.uniform(-0.25, 0.25) * min(depth, prev.hi[2] - prev.lo[2])
            if direction == 1:
                lo, hi = (prev.hi[0], -height, cz - depth / 2), (prev.hi[0] + width, 0.0, cz + depth / 2)
                axis, sign, coord = 0, 1, prev.hi[0]
            else:
                lo, hi = (prev.lo[0] - width, -height, cz - depth / 2), (prev.lo[0], 0.0, cz + depth / 2)
                axis, sign, coord = 0, -1, prev.lo[0]
        room = Room(lo, hi, min(1.1, 0.22 * min(width, depth)))
        if any(_overlap(r.lo, r.hi, room.lo, room.hi, gap=-1e-9) for r in rooms):
            return None
        lateral = 2 - axis
        li = 0 if lateral == 0 else 1
        zone_lo = max(prev.free_zone()[0][li], room.free_zone()[0][li]) + 0.1
        zone_hi = min(prev.free_zone()[1][li], room.free_zone()[1][li]) - 0.1
        if zone_hi - zone_lo < 0.2:
            return None
        center = rng.uniform(zone_lo, zone_hi)
        half = rng.uniform(0.45, 0.7)
        door_h = rng.uniform(2.0, 2.3)
        dlo, dhi = [0.0, -door_h, 0.0], [0.0, 0.0, 0.0]
        dlo[axis] = dhi[axis] = coord
        dlo[lateral], dhi[lateral] = center - half, center + half
        doors.append(Door((k - 1, k), axis, sign, coord, tuple(dlo), tuple(dhi)))
        rooms.append(room)
    return rooms, doors


def _corridors(rooms, doors) -> list[tuple[np.ndarray, np.ndarray]]:
    """(x, z) rectangles in front of every doorway, on both sides, kept free of objects."""
    out = []
    for door in doors:
        reach = max(rooms[door.rooms[0]].band, rooms[door.rooms[1]].band) + 0.4
        lo = np.array([door.lo[0], door.lo[2]]) - 0.5
        hi = np.array([door.hi[0], door.hi[2]]) + 0.5
        i = 0 if door.axis == 0 else 1
        lo[i], hi[i] = door.coord - reach, door.coord + reach
        out.append((lo, hi))
    return out


def _place_objects(rng: np.random.Generator, rooms, doors):
    """Objects in each room's wall band, clear of each other and of the doorway corridors."""
    corridors = _corridors(rooms, doors)
    objects, owners = [], []
    for index, room in enumerate(rooms):
        footprints = []
        band = room.band
        hmax = (band - 0.1) / 2
        for _ in range(int(rng.integers(3, 6))):
            for _attempt in range(20):
                kind = int(rng.integers(4))  # box, sphere, cylinder, table (thin top on a post)
                half = rng.uniform(0.18, hmax, size=2)
                if kind in (1, 2):
                    half[1] = half[0]
                wall = int(rng.integers(4))  # -x, +x, -z, +z
                inset = rng.uniform(0.05, band - 2 * half.max() - 0.02)
                cx = rng.uniform(room.lo[0] + band, room.hi[0] - band)
                cz = rng.uniform(room.lo[2] + band, room.hi[2] - band)
                if wall == 0:
                    cx = room.lo[0] + inset + half[0]
                elif wall == 1:
                    cx = room.hi[0] - inset - half[0]
                elif wall == 2:
                    cz = room.lo[2] + inset + half[1]
                else:
                    cz = room.hi[2] - inset - half[1]
                lo, hi = np.array([cx, cz]) - half, np.array([cx, cz]) + half
                if any(_overlap(lo, hi, a, b, gap=0.08) for a, b in footprints + corridors):
                    continue
                footprints.append((lo, hi))
                if kind == 0:
                    tall = rng.uniform(0.3, 1.5)
                    objects.append(Box((lo[0], -tall, lo[1]), (hi[0], 0.0, hi[1])))
                elif kind == 1:
                    objects.append(Sphere((cx, -half[0], cz), half[0]))
                elif kind == 2:
                    objects.append(Cylinder((cx, cz), half[0], -rng.uniform(0.4, 2.2), 0.0))
                else:
                    top = rng.uniform(0.6, 0.95)
                    objects.append(Box((lo[0], -top - 0.04, lo[1]), (hi[0], -top, hi[1])))
                    owners.append(index)
                    objects.append(Cylinder((cx, cz), 0.05, -top, 0.0))
                owners.append(index)
                break
        for _ in range(int(rng.integers(1, 3))):  # paintings on the walls, clear of the doorways
            for _attempt in range(10):
                wall = int(rng.integers(4))
                axis = 0 if wall < 2 else 2
                lateral = 2 - axis
                coord = (room.lo[axis] + 0.01) if wall % 2 == 0 else (room.hi[axis] - 0.01)
                half = rng.uniform(0.25, 0.6)
                span = (room.lo[lateral] + half + 0.2, room.hi[lateral] - half - 0.2)
                if span[1] <= span[0]:
                    continue
                center = rng.uniform(*span)
                y_mid, y_half = -rng.uniform(1.3, 1.8), rng.uniform(0.2, 0.45)
                plo, phi = [0.0, y_mid - y_half, 0.0], [0.0, y_mid + y_half, 0.0]
                plo[axis] = phi[axis] = coord
                plo[lateral], phi[lateral] = center - half, center + half
                if any(
                    d.axis == axis
                    and abs(d.coord - coord) < 0.05
                    and d.lo[lateral] - 0.1 < phi[lateral]
                    and plo[lateral] < d.hi[lateral] + 0.1
                    for d in doors
                ):
                    continue
                objects.append(Panel(axis, tuple(plo), tuple(phi)))
                owners.append(index)
                break
    return objects, owners


def generate_layout(rng: np.random.Generator, num_rooms: int) -> Layout:
    """Draw a layout of ``num_rooms`` (1 to 3) connected rooms and their objects from ``rng``."""
    if not 1 <= num_rooms <= 3:
        raise ValueError(f"rooms must be 1, 2 or 3, got {num_rooms}")
    for _ in range(200):
        drawn = _rooms_and_doors(rng, num_rooms)
        if drawn is not None:
            break
    else:  # pragma: no cover - the draw fits within a few tries
        raise RuntimeError("no room layout fitted in 200 draws")
    rooms, doors = drawn
    objects, owners = _place_objects(rng, rooms, doors)
    return Layout(tuple(rooms), tuple(doors), tuple(objects), tuple(owners))
