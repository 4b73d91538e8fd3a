"""A built-in synthetic scene with exact ground truth, rendered with NumPy (no downloads).

The scene is a closed textured room (floor, ceiling, four walls) holding two textured boxes
and a textured sphere. Every pixel's ray is intersected analytically with every surface, so
depth, points and cameras are exact (computed in float64, returned as float32) and every
pixel hits some surface (depth > 0 everywhere).

Conventions match ``xsv_jax.geometry``: OpenCV axes (x right, y down, z forward), extrinsic
= camera-from-world ``[R | t]``, integer pixel coordinates (u = column, v = row; the ray of
pixel (u, v) goes through ``K^-1 [u, v, 1]``), principal point (W/2, H/2), depth = camera
z. The first camera is the world frame (``extrinsic[0] = [I | 0]``), so "up" is -y and the
floor lies at y = +1.5.

The camera path is fixed (it does not depend on the seed): the camera slides right and
forward, rises slightly in the middle, and yaws toward the room centre, with small smooth
pitch and roll. ``synthetic_scene`` runs the path once over its frames; ``scene_frames``
renders an endless stream, one frame at a time, on which the camera runs the path in
``span`` frames, then back, and so on. The seed changes colours, textures and small offsets of the objects.
Shading is Lambertian with a fixed light, so the images are consistent across views.

Procedural scenes (``procedural_scene``, ``procedural_frames``, ``ProceduralScene``; built in
``xsv_jax.scenes``): per seed, two or three connected rooms of varied sizes joined by
doorways, boxes, spheres, capped cylinders, tables and paintings, textures with noise,
checkers and stripes at several scales, seeded lighting, and a camera trajectory of one of
``TRAJECTORIES`` (walk, orbit, handheld, fast_turns, revisit), with the same ground truth and
conventions as the fixed scene here.
"""

from __future__ import annotations

import numpy as np

from xsv_jax.scenes.frames import check_image_hw, frame_stream
from xsv_jax.scenes.procedural import (
    PROCEDURAL_SPAN,
    TRAJECTORIES,
    ProceduralScene,
    procedural_frames,
    procedural_scene,
)

__all__ = [
    "synthetic_scene",
    "scene_frames",
    "scene_frame",
    "camera_pose",
    "camera_path",
    "scene_intrinsic",
    "DEFAULT_SPAN",
    "ProceduralScene",
    "procedural_scene",
    "procedural_frames",
    "TRAJECTORIES",
    "PROCEDURAL_SPAN",
]

_ROOM_LO = np.array([-4.0, -2.5, -3.0])  # x (left), y (ceiling), z (behind the start)
_ROOM_HI = np.array([4.0, 1.5, 10.0])  # x (right), y (floor), z (back wall)
_LIGHT = np.array([0.35, -0.8, -0.45]) / np.linalg.norm([0.35, -0.8, -0.45])
_NUM_MATERIALS = 6 + 2 + 1  # room faces (-x, +x, -y, +y, -z, +z), two boxes, one sphere
_FOV_W_DEG = 60.0
#: Frames of one pass along the path in ``scene_frames`` (an endless stream).
DEFAULT_SPAN = 64


# ----------------------------------------------------------------------------- cameras


def _rot_x(a: float) -> np.ndarray:
    """Rotation about x by ``a`` radians, [3, 3]."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    """Rotation about y by ``a`` radians, [3, 3]."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a: float) -> np.ndarray:
    """Rotation about z by ``a`` radians, [3, 3]."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _path_phase(index: int, span: int) -> float:
    """Position along the path, in [0, 1], of frame ``index`` for a path of ``span`` frames.

    Past the end the camera turns back (a triangle wave), so the path goes on forever and the
    first ``span`` frames are the same whatever the number of frames.
    """
    if span <= 1:
        return 0.0
    lap, rest = divmod(index, span - 1)
    s = rest / (span - 1)
    return 1.0 - s if lap % 2 else s


def camera_pose(index: int, span: int) -> np.ndarray:
    """Camera-from-world extrinsic ``[R | t]`` [3, 4] float64 of frame ``index`` (>= 0).

    The camera runs along the path in ``span`` frames, then back, and so on.
    """
    s = _path_phase(index, span)
    center = np.array([0.9 * s, -0.25 * np.sin(np.pi * s), 0.8 * s])
    yaw, pitch, roll = -0.2 * s, 0.06 * np.sin(np.pi * s), 0.03 * np.sin(2 * np.pi * s)
    cam_to_world = _rot_y(yaw) @ _rot_x(pitch) @ _rot_z(roll)
    rot = cam_to_world.T
    return np.concatenate([rot, (-rot @ center)[:, None]], axis=1)


def camera_path(num_frames: int, span: int | None = None) -> np.ndarray:
    """The scene's smooth camera path as camera-from-world extrinsics.

    Args:
        num_frames: S >= 1.
        span: frames for one pass along the path (default S: the whole path once); with a
            smaller span the camera goes back and forth.

    Returns:
        [S, 3, 4] float64 ``[R | t]``; frame 0 is ``[I | 0]``.
    """
    span = num_frames if span is None else span
    return np.stack([camera_pose(i, span) for i in range(num_frames)])


def scene_intrinsic(image_hw: tuple[int, int]) -> np.ndarray:
    """Pinhole intrinsics for the scene: 60 degree horizontal FoV, square pixels.

    Args:
        image_hw: (H, W).

    Returns:
        [3, 3] float64 with principal point (W/2, H/2).
    """
    height, width = image_hw
    focal = (width / 2) / np.tan(np.deg2rad(_FOV_W_DEG) / 2)
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])


# ----------------------------------------------------------------------------- ray casting


def _safe(d: np.ndarray) -> np.ndarray:
    """Ray direction components with exact zeros replaced by a tiny value (no 0 division)."""
    return np.where(d == 0, 1e-30, d)


def _hit_room(origin: np.ndarray, direction: np.ndarray):
    """Exit of rays [N, 3] from inside the room: t [N] and face material id [N] (0..5)."""
    d = _safe(direction)
    bound = np.where(d > 0, _ROOM_HI, _ROOM_LO)
    t_axis = (bound - origin) / d  # [N, 3], all > 0 from inside
    axis = np.argmin(t_axis, axis=-1)
    t = np.take_along_axis(t_axis, axis[:, None], axis=-1)[:, 0]
    side = np.take_along_axis(d, axis[:, None], axis=-1)[:, 0] > 0
    return t, 2 * axis + side.astype(np.int64)


def _hit_box(origin, direction, lo, hi):
    """Ray [N, 3] / box intersection (slab method): t [N] (inf on a miss) and face axis [N]."""
    d = _safe(direction)
    t1 = (lo - origin) / d
    t2 = (hi - origin) / d
    t_near = np.minimum(t1, t2)
    t_far = np.maximum(t1, t2)
    t_min = t_near.max(axis=-1)
    t_max = t_far.min(axis=-1)
    hit = (t_max >= t_min) & (t_min > 1e-6)
    return np.where(hit, t_min, np.inf), np.argmax(t_near, axis=-1)


def _hit_sphere(origin, direction, center, radius):
    """Ray [N, 3] / sphere intersection: nearest t > 0 [N] (inf on a miss)."""
    oc = origin - center
    a = np.sum(direction * direction, axis=-1)
    b = 2 * np.sum(direction * oc, axis=-1)
    c = np.sum(oc * oc, axis=-1) - radius**2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


def _objects(rng: np.random.Generator) -> dict:
    """Seeded object placement: two boxes resting on the floor and a sphere on the floor."""
    jit = rng.uniform(-0.15, 0.15, size=6)
    floor = _ROOM_HI[1]
    box_a = (np.array([-2.2 + jit[0], floor - 1.2, 4.2 + jit[1]]), np.array([-0.9 + jit[0], floor, 5.6 + jit[1]]))
    box_b = (np.array([0.9 + jit[2], floor - 1.8, 6.2 + jit[3]]), np.array([2.2 + jit[2], floor, 7.4 + jit[3]]))
    radius = 0.6
    sphere = (np.array([0.2 + jit[4], floor - radius, 3.6 + jit[5]]), radius)
    return {"boxes": (box_a, box_b), "sphere": sphere}


def _cast(origin, direction, objects):
    """Nearest hit of rays [N, 3]: t [N], material id [N], face axis [N] (-1 = sphere)."""
    t, material = _hit_room(origin, direction)
    axis = material // 2
    for k, (lo, hi) in enumerate(objects["boxes"]):
        t_box, axis_box = _hit_box(origin, direction, lo, hi)
        closer = t_box < t
        t = np.where(closer, t_box, t)
        material = np.where(closer, 6 + k, material)
        axis = np.where(closer, axis_box, axis)
    center, radius = objects["sphere"]
    t_sph = _hit_sphere(origin, direction, center, radius)
    closer = t_sph < t
    t = np.where(closer, t_sph, t)
    material = np.where(closer, 8, material)
    axis = np.where(closer, -1, axis)
    return t, material, axis


# ----------------------------------------------------------------------------- shading


def _normals(points, axis, direction, sphere_center) -> np.ndarray:
    """Unit surface normals [N, 3] facing the camera."""
    n = np.zeros_like(points)
    flat = axis >= 0
    n[flat, axis[flat]] = 1.0
    sph = ~flat
    n[sph] = points[sph] - sphere_center
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    facing = np.sum(n * direction, axis=-1) > 0
    n[facing] *= -1
    return n


def _surface_coords(points, axis, sphere) -> tuple[np.ndarray, np.ndarray]:
    """2-D texture coordinates (a, b) [N] on each surface (in-plane world coordinates)."""
    first = np.array([1, 0, 0])  # for face axis 0 use (y, z); 1 -> (x, z); 2 -> (x, y)
    second = np.array([2, 2, 1])
    ax = np.maximum(axis, 0)
    a = np.take_along_axis(points, first[ax][:, None], axis=-1)[:, 0]
    b = np.take_along_axis(points, second[ax][:, None], axis=-1)[:, 0]
    center, radius = sphere
    rel = points - center
    sph = axis < 0
    a = np.where(sph, radius * np.arctan2(rel[:, 0], rel[:, 2]), a)
    b = np.where(sph, rel[:, 1], b)
    return a, b


def _value_noise(grid: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Periodic bilinear value noise from ``grid`` [G, G] at coordinates (a, b) [N] -> [N]."""
    size = grid.shape[0]
    a0 = np.floor(a)
    b0 = np.floor(b)
    fa = a - a0
    fb = b - b0
    ia = a0.astype(np.int64) % size
    ib = b0.astype(np.int64) % size
    ja = (ia + 1) % size
    jb = (ib + 1) % size
    top = grid[ia, ib] * (1 - fb) + grid[ia, jb] * fb
    bottom = grid[ja, ib] * (1 - fb) + grid[ja, jb] * fb
    return top * (1 - fa) + bottom * fa


def _shade(points, material, axis, direction, objects, rng) -> np.ndarray:
    """RGB [N, 3] in [0, 1]: checker + value noise + stripes, Lambertian-lit."""
    base = rng.uniform(0.25, 0.95, size=(_NUM_MATERIALS, 3))
    checker_size = rng.uniform(0.3, 0.8, size=_NUM_MATERIALS)
    noise_freq = rng.uniform(3.0, 8.0, size=_NUM_MATERIALS)
    stripe_freq = rng.uniform(4.0, 12.0, size=(_NUM_MATERIALS, 2))
    grid = rng.uniform(0.0, 1.0, size=(64, 64))

    a, b = _surface_coords(points, axis, objects["sphere"])
    size = checker_size[material]
    checker = (np.floor(a / size) + np.floor(b / size)) % 2
    noise = _value_noise(grid, a * noise_freq[material] + 7 * material, b * noise_freq[material])
    stripes = 0.5 + 0.5 * np.sin(stripe_freq[material, 0] * a + stripe_freq[material, 1] * b)
    albedo = base[material] * (0.45 + 0.25 * checker + 0.2 * noise + 0.1 * stripes)[:, None]

    normal = _normals(points, axis, direction, objects["sphere"][0])
    light = 0.55 + 0.45 * np.clip(np.sum(normal * -_LIGHT, axis=-1), 0, 1)
    return np.clip(albedo * light[:, None], 0.0, 1.0)


# ----------------------------------------------------------------------------- public


def _render(extrinsic: np.ndarray, image_hw: tuple[int, int], seed: int) -> dict:
    """Ray-cast the scene from cameras ``extrinsic`` [S, 3, 4]; see ``synthetic_scene``."""
    height, width = image_hw
    num_frames = len(extrinsic)
    rng = np.random.default_rng(seed)
    objects = _objects(rng)
    intrinsic = scene_intrinsic((height, width))
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    dir_cam = np.stack(
        [(u - intrinsic[0, 2]) / intrinsic[0, 0], (v - intrinsic[1, 2]) / intrinsic[1, 1], np.ones((height, width))],
        axis=-1,
    )  # z component 1, so the ray parameter t is the depth
    rot_c2w = np.swapaxes(extrinsic[:, :, :3], 1, 2)  # [S, 3, 3]
    centers = -np.einsum("sij,sj->si", rot_c2w, extrinsic[:, :, 3])  # [S, 3]
    direction = np.einsum("sij,hwj->shwi", rot_c2w, dir_cam).reshape(-1, 3)
    origin = np.repeat(centers, height * width, axis=0)

    t, material, axis = _cast(origin, direction, objects)
    points = origin + t[:, None] * direction
    colors = _shade(points, material, axis, direction, objects, rng)

    shape = (num_frames, height, width)
    return {
        "images": colors.reshape(shape + (3,)).astype(np.float32),
        "depth": t.reshape(shape).astype(np.float32),
        "extrinsic": extrinsic.astype(np.float32),
        "intrinsic": np.broadcast_to(intrinsic, (num_frames, 3, 3)).astype(np.float32),
        "points": points.reshape(shape + (3,)).astype(np.float32),
    }


def synthetic_scene(num_frames: int = 8, image_hw: tuple[int, int] = (168, 224), seed: int = 0):
    """Render the built-in synthetic scene with exact ground truth.

    Args:
        num_frames: S >= 1.
        image_hw: (H, W), both positive multiples of 14.
        seed: changes colours, textures and small object offsets (the camera path is fixed).

    Returns:
        dict with
          ``images``    [S, H, W, 3] float32 in [0, 1],
          ``depth``     [S, H, W] float32 camera z-depth (> 0 everywhere: the room is closed),
          ``extrinsic`` [S, 3, 4] float32 camera-from-world (frame 0 = ``[I | 0]``),
          ``intrinsic`` [S, 3, 3] float32 (principal point (W/2, H/2)),
          ``points``    [S, H, W, 3] float32 world points of every pixel, equal to
          ``unproject_depth_map_to_point_map(depth, extrinsic, intrinsic)`` up to float32
          rounding.
    """
    height, width = check_image_hw(image_hw)
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    return _render(camera_path(num_frames), (height, width), seed)


def scene_frames(
    image_hw: tuple[int, int] = (168, 224), seed: int = 0, span: int = DEFAULT_SPAN, start: int = 0, stride: int = 1
):
    """The synthetic scene as an endless stream, rendered one frame at a time.

    The camera runs along the path of ``synthetic_scene`` in ``span`` frames, then back, and so
    on, so any number of frames can be drawn in constant memory. Frame ``i`` equals frame ``i``
    of ``_render(camera_path(n, span))`` for any ``n > i``.

    Args:
        image_hw: (H, W), both positive multiples of 14.
        seed: as in ``synthetic_scene``.
        span: frames of one pass along the path (>= 1).
        start: index of the first frame.
        stride: step between the frames drawn (>= 1); the skipped ones are not rendered.

    Yields:
        ``(index, frame)``: ``frame`` holds the keys of ``synthetic_scene`` for one frame,
        without the frame axis (``images`` [H, W, 3], ``depth`` [H, W], ``extrinsic`` [3, 4],
        ``intrinsic`` [3, 3], ``points`` [H, W, 3]).
    """
    yield from frame_stream(lambda index: scene_frame(index, image_hw, seed, span), image_hw, span, start, stride)


def scene_frame(index: int, image_hw: tuple[int, int] = (168, 224), seed: int = 0, span: int = DEFAULT_SPAN) -> dict:
    """Frame ``index`` of ``scene_frames(image_hw, seed, span)`` (keys without the frame axis)."""
    frame = _render(camera_pose(index, span)[None], check_image_hw(image_hw), seed)
    return {k: v[0] for k, v in frame.items()}
