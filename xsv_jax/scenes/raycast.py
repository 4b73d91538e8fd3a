"""Exact vectorised ray casting against a ``Layout`` (NumPy, float64).

Room walls, floors and ceilings are one-sided rectangles (a ray hits a room's face only on its
way out of that room), minus the doorway they hold; panels are two-sided rectangles; boxes,
spheres and vertical capped cylinders are solids. Every ray from inside the rooms hits some
surface, since the rooms and their doorways are closed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xsv_jax.scenes.layout import Box, Cylinder, Layout, Panel, Sphere

__all__ = ["Geometry", "Hits", "compile_layout", "cast_rays"]

_T_MIN = 1e-7
_EPS = 1e-9


@dataclass(frozen=True, eq=False)
class Geometry:
    """A layout as arrays; every surface has a material index (room faces first, 6 per room in
    the order -x, +x, -y (ceiling), +y (floor), -z, +z; then one per object).

    Rectangles [F]: ``rect_axis``, ``rect_coord``, ``rect_lo`` / ``rect_hi`` [F, 3] (the plane
    axis spans +-inf), ``rect_hole_lo`` / ``rect_hole_hi`` [F, 3] (empty: +inf / -inf),
    ``rect_side`` [F] (+1 / -1: hit only by rays going that way along the axis; 0: both).
    Boxes [B]: ``box_lo`` / ``box_hi`` [B, 3]. Spheres [P]: ``sph_center`` [P, 3], ``sph_radius``.
    Cylinders [C]: ``cyl_center`` [C, 2] (x, z), ``cyl_radius``, ``cyl_y`` [C, 2] (lo, hi).
    """

    rect_axis: np.ndarray
    rect_coord: np.ndarray
    rect_lo: np.ndarray
    rect_hi: np.ndarray
    rect_hole_lo: np.ndarray
    rect_hole_hi: np.ndarray
    rect_side: np.ndarray
    rect_material: np.ndarray
    box_lo: np.ndarray
    box_hi: np.ndarray
    box_material: np.ndarray
    sph_center: np.ndarray
    sph_radius: np.ndarray
    sph_material: np.ndarray
    cyl_center: np.ndarray
    cyl_radius: np.ndarray
    cyl_y: np.ndarray
    cyl_material: np.ndarray
    num_materials: int


@dataclass(frozen=True, eq=False)
class Hits:
    """Nearest hits of N rays: ``t`` [N] (ray parameter), ``material`` [N], ``normal`` [N, 3]
    (unit, facing the ray's origin), ``uv`` [N, 2] (texture coordinates in metres on the
    surface)."""

    t: np.ndarray
    material: np.ndarray
    normal: np.ndarray
    uv: np.ndarray


def compile_layout(layout: Layout) -> Geometry:
    """The arrays of ``layout``'s surfaces (see ``Geometry``)."""
    inf = np.inf
    rects = []  # (axis, coord, lo, hi, hole_lo, hole_hi, side, material)
    for r, room in enumerate(layout.rooms):
        lo, hi = np.array(room.lo), np.array(room.hi)
        for axis in range(3):
            for side, coord in ((-1, lo[axis]), (1, hi[axis])):
                rlo, rhi = lo.copy(), hi.copy()
                rlo[axis], rhi[axis] = -inf, inf
                hole_lo, hole_hi = np.full(3, inf), np.full(3, -inf)
                for door in layout.doors:
                    if door.axis == axis and r in door.rooms:
                        towards = door.sign if r == door.rooms[0] else -door.sign
                        if towards == side:
                            hole_lo, hole_hi = np.array(door.lo), np.array(door.hi)
                            hole_lo[axis], hole_hi[axis] = -inf, inf
                rects.append((axis, coord, rlo, rhi, hole_lo, hole_hi, side, 6 * r + 2 * axis + (side > 0)))
    base = 6 * len(layout.rooms)
    boxes, spheres, cylinders = [], [], []
    for k, obj in enumerate(layout.objects):
        material = base + k
        if isinstance(obj, Panel):
            rlo, rhi = np.array(obj.lo, float), np.array(obj.hi, float)
            coord = rlo[obj.axis]
            rlo[obj.axis], rhi[obj.axis] = -inf, inf
            rects.append((obj.axis, coord, rlo, rhi, np.full(3, inf), np.full(3, -inf), 0, material))
        elif isinstance(obj, Box):
            boxes.append((obj.lo, obj.hi, material))
        elif isinstance(obj, Sphere):
            spheres.append((obj.center, obj.radius, material))
        elif isinstance(obj, Cylinder):
            cylinders.append((obj.center_xz, obj.radius, (obj.y_lo, obj.y_hi), material))
        else:  # pragma: no cover
            raise TypeError(f"unknown object {obj!r}")

    def col(items, i, shape, dtype=float):
        return np.array([it[i] for it in items], dtype=dtype).reshape((len(items),) + shape)

    return Geometry(
        rect_axis=col(rects, 0, (), np.int64),
        rect_coord=col(rects, 1, ()),
        rect_lo=col(rects, 2, (3,)),
        rect_hi=col(rects, 3, (3,)),
        rect_hole_lo=col(rects, 4, (3,)),
        rect_hole_hi=col(rects, 5, (3,)),
        rect_side=col(rects, 6, (), np.int64),
        rect_material=col(rects, 7, (), np.int64),
        box_lo=col(boxes, 0, (3,)),
        box_hi=col(boxes, 1, (3,)),
        box_material=col(boxes, 2, (), np.int64),
        sph_center=col(spheres, 0, (3,)),
        sph_radius=col(spheres, 1, ()),
        sph_material=col(spheres, 2, (), np.int64),
        cyl_center=col(cylinders, 0, (2,)),
        cyl_radius=col(cylinders, 1, ()),
        cyl_y=col(cylinders, 2, (2,)),
        cyl_material=col(cylinders, 3, (), np.int64),
        num_materials=base + len(layout.objects),
    )


def _safe(d: np.ndarray) -> np.ndarray:
    """Direction components with exact zeros replaced by a tiny value (no 0 division)."""
    return np.where(d == 0, 1e-30, d)


def _at(origin: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Points ``origin + t * d`` [N, 3], with the origin where ``t`` is inf (no hit)."""
    return origin + np.where(np.isfinite(t), t, 0.0)[:, None] * d


def _nearest(t: np.ndarray):
    """Per-ray argmin over candidates ``t`` [N, K]: (t [N], index [N]); inf where K = 0."""
    if t.shape[1] == 0:
        return np.full(t.shape[0], np.inf), np.zeros(t.shape[0], np.int64)
    k = np.argmin(t, axis=1)
    return t[np.arange(len(t)), k], k


def _axis_normal(axis: np.ndarray) -> np.ndarray:
    n = np.zeros((len(axis), 3))
    n[np.arange(len(axis)), axis] = 1.0
    return n


def _plane_uv(points: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """In-plane coordinates of points on planes normal to ``axis``: (y, z), (x, z) or (x, y)."""
    first = np.array([1, 0, 0])[axis]
    second = np.array([2, 2, 1])[axis]
    rows = np.arange(len(points))
    return np.stack([points[rows, first], points[rows, second]], axis=-1)


def cast_rays(geom: Geometry, origin: np.ndarray, direction: np.ndarray) -> Hits:
    """Nearest surface hit of rays ``origin + t * direction`` (t > 0), origins [N, 3] in free space,
    directions [N, 3] (any length; ``t`` is in units of the direction's length)."""
    n = len(origin)
    d = _safe(direction)
    rows = np.arange(n)
    best_t = np.full(n, np.inf)
    best_m = np.zeros(n, np.int64)
    best_n = np.zeros((n, 3))
    best_uv = np.zeros((n, 2))

    def take(t, material, normal, uv):
        closer = t < best_t
        best_t[closer] = t[closer]
        best_m[closer] = material[closer]
        best_n[closer] = normal[closer]
        best_uv[closer] = uv[closer]

    # rectangles
    if len(geom.rect_axis):
        axis = geom.rect_axis
        da = d[:, axis]
        t = (geom.rect_coord - origin[:, axis]) / da  # [N, F]
        p = origin[:, None, :] + t[..., None] * d[:, None, :]
        inside = np.all((p >= geom.rect_lo - _EPS) & (p <= geom.rect_hi + _EPS), axis=-1)
        hole = np.all((p > geom.rect_hole_lo) & (p < geom.rect_hole_hi), axis=-1)
        side_ok = (geom.rect_side == 0) | (np.sign(da) == geom.rect_side)
        t = np.where(inside & ~hole & side_ok & (t > _T_MIN), t, np.inf)
        t_r, k = _nearest(t)
        pts = _at(origin, d, t_r)
        take(t_r, geom.rect_material[k], _axis_normal(axis[k]), _plane_uv(pts, axis[k]))
    # boxes (slabs)
    if len(geom.box_lo):
        t1 = (geom.box_lo[None] - origin[:, None]) / d[:, None]
        t2 = (geom.box_hi[None] - origin[:, None]) / d[:, None]
        t_near = np.minimum(t1, t2)
        t_enter = t_near.max(axis=-1)
        t_exit = np.maximum(t1, t2).min(axis=-1)
        t = np.where((t_exit >= t_enter) & (t_enter > _T_MIN), t_enter, np.inf)
        t_b, k = _nearest(t)
        face = np.argmax(t_near[rows, k], axis=-1)
        pts = _at(origin, d, t_b)
        take(t_b, geom.box_material[k], _axis_normal(face), _plane_uv(pts, face))
    # spheres
    if len(geom.sph_radius):
        oc = origin[:, None] - geom.sph_center[None]
        a = np.sum(d * d, axis=-1)[:, None]
        b = 2 * np.sum(d[:, None] * oc, axis=-1)
        c = np.sum(oc * oc, axis=-1) - geom.sph_radius**2
        disc = b * b - 4 * a * c
        t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        t = np.where((disc >= 0) & (t > _T_MIN), t, np.inf)
        t_s, k = _nearest(t)
        pts = _at(origin, d, t_s)
        rel = pts - geom.sph_center[k]
        normal = rel / geom.sph_radius[k][:, None]
        uv = np.stack([geom.sph_radius[k] * np.arctan2(rel[:, 0], rel[:, 2]), rel[:, 1]], axis=-1)
        take(t_s, geom.sph_material[k], normal, uv)
    # vertical capped cylinders
    if len(geom.cyl_radius):
        ox = origin[:, None, 0] - geom.cyl_center[None, :, 0]
        oz = origin[:, None, 2] - geom.cyl_center[None, :, 1]
        dx, dy, dz = d[:, None, 0], d[:, None, 1], d[:, None, 2]
        a = dx * dx + dz * dz
        b = 2 * (ox * dx + oz * dz)
        c = ox * ox + oz * oz - geom.cyl_radius**2
        disc = b * b - 4 * a * c
        t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(a, 1e-300))
        y_side = origin[:, None, 1] + t_side * dy
        ok = (disc >= 0) & (a > 1e-18) & (t_side > _T_MIN) & (y_side >= geom.cyl_y[:, 0]) & (y_side <= geom.cyl_y[:, 1])
        t_side = np.where(ok, t_side, np.inf)
        caps = []
        for j in range(2):
            t_cap = (geom.cyl_y[:, j] - origin[:, None, 1]) / dy
            rx, rz = ox + t_cap * dx, oz + t_cap * dz
            ok = (rx * rx + rz * rz <= geom.cyl_radius**2) & (t_cap > _T_MIN)
            caps.append(np.where(ok, t_cap, np.inf))
        t_all = np.stack([t_side, caps[0], caps[1]], axis=-1)  # [N, C, 3]
        part = np.argmin(t_all, axis=-1)
        t_c, k = _nearest(np.min(t_all, axis=-1))
        part = part[rows, k]
        pts = _at(origin, d, t_c)
        rel = pts - np.stack([geom.cyl_center[k, 0], pts[:, 1], geom.cyl_center[k, 1]], axis=-1)
        radial = rel / geom.cyl_radius[k][:, None]
        side = part == 0
        normal = np.where(side[:, None], radial, np.array([0.0, 1.0, 0.0]))
        uv = np.where(
            side[:, None],
            np.stack([geom.cyl_radius[k] * np.arctan2(rel[:, 0], rel[:, 2]), pts[:, 1]], axis=-1),
            pts[:, [0, 2]],
        )
        take(t_c, geom.cyl_material[k], normal, uv)

    facing = np.sum(best_n * d, axis=-1) > 0
    best_n[facing] *= -1
    best_n /= np.maximum(np.linalg.norm(best_n, axis=-1, keepdims=True), 1e-300)
    return Hits(best_t, best_m, best_n, best_uv)
