"""Procedural scenes: a seed gives a layout of rooms and objects, materials, lighting and a
camera trajectory; frames are ray-cast on demand with exact ground truth.

World frame: the first camera's (``extrinsic`` of frame 0 is ``[I | 0]``), OpenCV axes, as in
``xsv_jax.scene``; the layout itself lives in scene coordinates (y down, floor at y = 0), and
``world_from_scene`` maps one to the other. Intrinsics: pinhole with ``fov_deg`` horizontal
field of view, square pixels, principal point (W/2, H/2), integer pixel coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterator

import numpy as np

from xsv_jax.scenes.frames import check_image_hw, frame_stream
from xsv_jax.scenes.layout import Box, Cylinder, Layout, Sphere, generate_layout
from xsv_jax.scenes.raycast import Geometry, cast_rays, compile_layout
from xsv_jax.scenes.shading import Lighting, Materials, draw_lighting, draw_materials, shade
from xsv_jax.scenes.trajectories import KINDS, Trajectory, make_trajectory

__all__ = [
    "ProceduralScene",
    "procedural_scene",
    "procedural_frames",
    "TRAJECTORIES",
    "PROCEDURAL_SPAN",
    "CAMERA_CLEARANCE",
]

#: Trajectory kinds of ``ProceduralScene.from_seed``.
TRAJECTORIES = KINDS
#: Frames of one pass along the trajectory in ``procedural_frames`` (an endless stream).
PROCEDURAL_SPAN = 64
#: Distance (metres) the trajectories keep between the camera centre and every surface.
CAMERA_CLEARANCE = 0.3


def _fibonacci_sphere(num: int) -> np.ndarray:
    """``num`` unit vectors spread evenly over the sphere, [num, 3]."""
    i = np.arange(num) + 0.5
    z = 1 - 2 * i / num
    r = np.sqrt(1 - z * z)
    phi = np.pi * (1 + 5**0.5) * i
    return np.stack([r * np.cos(phi), z, r * np.sin(phi)], axis=-1)


_PROBES = _fibonacci_sphere(128)


def _inside_solids(layout: Layout, points: np.ndarray) -> np.ndarray:
    """Whether each point [N, 3] (scene coordinates) is inside a solid object, [N] bool."""
    inside = np.zeros(len(points), bool)
    for obj in layout.objects:
        if isinstance(obj, Box):
            inside |= np.all((points > np.array(obj.lo)) & (points < np.array(obj.hi)), axis=-1)
        elif isinstance(obj, Sphere):
            inside |= np.linalg.norm(points - np.array(obj.center), axis=-1) < obj.radius
        elif isinstance(obj, Cylinder):
            r = np.hypot(points[:, 0] - obj.center_xz[0], points[:, 2] - obj.center_xz[1])
            inside |= (r < obj.radius) & (points[:, 1] > obj.y_lo) & (points[:, 1] < obj.y_hi)
    return inside


@dataclass(frozen=True, eq=False)
class ProceduralScene:
    """A procedural scene: ``layout`` (rooms, doorways, objects), ``materials`` (one per
    surface: 6 per room, then one per object), ``lighting`` and a camera ``trajectory``.

    Build one with ``from_seed``; ``render`` / ``frames`` / ``sequence`` ray-cast frames with
    the keys of ``xsv_jax.scene.synthetic_scene``.
    """

    seed: int
    layout: Layout
    materials: Materials = field(repr=False)
    lighting: Lighting = field(repr=False)
    trajectory: Trajectory = field(repr=False)
    fov_deg: float = 60.0

    @classmethod
    def from_seed(
        cls, seed: int = 0, trajectory: str = "walk", rooms: int | None = None, fov_deg: float = 60.0
    ) -> "ProceduralScene":
        """The scene of ``seed`` (deterministic: same arguments, same scene).

        Args:
            seed: any non-negative int.
            trajectory: one of ``TRAJECTORIES`` (``walk``, ``orbit``, ``handheld``,
                ``fast_turns``, ``revisit``).
            rooms: 1, 2 or 3 connected rooms (default: 2 or 3, drawn from the seed);
                ``revisit`` needs at least 2.
            fov_deg: horizontal field of view.
        """
        if trajectory not in TRAJECTORIES:
            raise ValueError(f"unknown trajectory {trajectory!r}; known: {', '.join(TRAJECTORIES)}")
        seed = int(seed)
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        if rooms is None:
            rooms = int(np.random.default_rng([seed, 9]).integers(2, 4))
        if trajectory == "revisit" and rooms < 2:
            raise ValueError("the revisit trajectory needs rooms >= 2")
        for attempt in range(100):
            layout = generate_layout(np.random.default_rng([seed, 0, attempt]), rooms)
            geom = compile_layout(layout)
            traj = make_trajectory(
                trajectory,
                layout,
                np.random.default_rng([seed, 3, attempt]),
                lambda p, g=geom, lay=layout: _free(lay, g, p, CAMERA_CLEARANCE),
                turn_seed=seed,
            )
            if traj is not None:
                break
        else:  # pragma: no cover - a layout fits within a few draws
            raise RuntimeError(f"no {trajectory} trajectory fitted a layout of seed {seed}")
        materials = draw_materials(np.random.default_rng([seed, 1]), geom.num_materials)
        lighting = draw_lighting(np.random.default_rng([seed, 2]), layout.rooms)
        scene = cls(seed, layout, materials, lighting, traj, float(fov_deg))
        object.__setattr__(scene, "geometry", geom)  # the cached_property's value, computed once
        return scene

    @cached_property
    def geometry(self) -> Geometry:
        """The layout as arrays for the ray caster."""
        return compile_layout(self.layout)

    # ------------------------------------------------------------------------- cameras

    def intrinsic(self, image_hw: tuple[int, int]) -> np.ndarray:
        """Pinhole intrinsics [3, 3] float64 for (H, W): square pixels, principal point (W/2, H/2)."""
        height, width = image_hw
        focal = (width / 2) / np.tan(np.deg2rad(self.fov_deg) / 2)
        return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])

    def scene_pose(self, index: int, span: int = PROCEDURAL_SPAN, base: bool = False) -> np.ndarray:
        """Camera-from-scene ``[R | t]`` [3, 4] float64 of frame ``index``; ``base``: the
        hand-held trajectory without its perturbation."""
        return self.trajectory.pose(int(index), int(span), base=base)

    @cached_property
    def world_from_scene(self) -> np.ndarray:
        """``[R | t]`` [3, 4] float64 mapping scene coordinates to world (first-camera) ones."""
        return self.trajectory.pose(0, PROCEDURAL_SPAN)

    def pose(self, index: int, span: int = PROCEDURAL_SPAN, base: bool = False) -> np.ndarray:
        """Camera-from-world ``[R | t]`` [3, 4] float64 of frame ``index`` (>= 0); frame 0 is
        ``[I | 0]``. The camera runs one pass (walk) or one turn (orbit, revisit) in ``span``
        frames."""
        if index == 0 and not base:
            return np.eye(3, 4)
        ext = self.scene_pose(index, span, base)
        w = self.world_from_scene
        rot = ext[:, :3] @ w[:, :3].T
        return np.concatenate([rot, (ext[:, 3] - rot @ w[:, 3])[:, None]], axis=1)

    def camera_centers(self, num_frames: int, span: int | None = None, base: bool = False) -> np.ndarray:
        """World camera centres [S, 3] float64 of frames 0..S-1 (``span`` default S)."""
        span = num_frames if span is None else span
        out = []
        for i in range(num_frames):
            ext = self.pose(i, span, base)
            out.append(-ext[:, :3].T @ ext[:, 3])
        return np.stack(out)

    # ------------------------------------------------------------------------- queries

    def to_scene(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] in scene coordinates."""
        w = self.world_from_scene
        return (np.asarray(points, np.float64) - w[:, 3]) @ w[:, :3]

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ray parameter t [N] of the nearest hit of world rays ``origins + t * directions``
        (origins [N, 3] in free space, directions [N, 3])."""
        w = self.world_from_scene
        return cast_rays(self.geometry, self.to_scene(origins), np.asarray(directions, np.float64) @ w[:, :3]).t

    def trace(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit of world rays: (t [N], RGB [N, 3] float64 in [0, 1]), the colour as rendered."""
        w = self.world_from_scene
        origin, direction = self.to_scene(origins), np.asarray(directions, np.float64) @ w[:, :3]
        hits = cast_rays(self.geometry, origin, direction)
        points = origin + hits.t[:, None] * direction
        return hits.t, shade(self.materials, self.lighting, points, hits.normal, hits.material, hits.uv)

    def is_free(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether world points [N, 3] are inside the rooms, outside every object and at least
        ``margin`` from every surface (measured along 128 probe rays), [N] bool."""
        return _free(self.layout, self.geometry, self.to_scene(points), margin)

    def room_of(self, points: np.ndarray) -> np.ndarray:
        """Index of the room holding each world point [N, 3] (-1: none), [N] int."""
        p = self.to_scene(points)
        out = np.full(len(p), -1)
        for k, room in enumerate(self.layout.rooms):
            inside = np.all((p > np.array(room.lo)) & (p < np.array(room.hi)), axis=-1)
            out = np.where((out < 0) & inside, k, out)
        return out

    # ------------------------------------------------------------------------- rendering

    def render_pose(self, extrinsic: np.ndarray, image_hw: tuple[int, int]) -> dict:
        """Ray-cast the camera ``extrinsic`` (camera-from-world [3, 4]) at (H, W); keys as ``render``."""
        height, width = check_image_hw(image_hw)
        k = self.intrinsic((height, width))
        v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
        dir_cam = np.stack(
            [(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones((height, width))], axis=-1
        ).reshape(-1, 3)  # z = 1: the ray parameter is the depth
        extrinsic = np.asarray(extrinsic, np.float64)
        w = self.world_from_scene
        rot_c2s = w[:, :3].T @ extrinsic[:, :3].T  # camera to scene
        center_w = -extrinsic[:, :3].T @ extrinsic[:, 3]
        origin = np.broadcast_to(self.to_scene(center_w), dir_cam.shape)
        direction = dir_cam @ rot_c2s.T
        hits = cast_rays(self.geometry, origin, direction)
        points_s = origin + hits.t[:, None] * direction
        colors = shade(self.materials, self.lighting, points_s, hits.normal, hits.material, hits.uv)
        points_w = points_s @ w[:, :3].T + w[:, 3]
        return {
            "images": colors.reshape(height, width, 3).astype(np.float32),
            "depth": hits.t.reshape(height, width).astype(np.float32),
            "extrinsic": extrinsic.astype(np.float32),
            "intrinsic": k.astype(np.float32),
            "points": points_w.reshape(height, width, 3).astype(np.float32),
        }

    def render(self, index: int, image_hw: tuple[int, int] = (112, 112), span: int = PROCEDURAL_SPAN) -> dict:
        """Frame ``index`` with exact ground truth.

        Returns:
            dict with ``images`` [H, W, 3] float32 in [0, 1], ``depth`` [H, W] float32 camera
            z-depth (> 0 everywhere), ``extrinsic`` [3, 4] float32 camera-from-world,
            ``intrinsic`` [3, 3] float32, ``points`` [H, W, 3] float32 world points.
        """
        return self.render_pose(self.pose(index, span), image_hw)

    def frames(
        self, image_hw: tuple[int, int] = (112, 112), span: int = PROCEDURAL_SPAN, start: int = 0, stride: int = 1
    ) -> Iterator[tuple[int, dict]]:
        """Endless stream of ``(index, frame)``, each frame rendered when drawn (constant memory);
        frame ``i`` equals ``render(i, image_hw, span)``."""
        yield from frame_stream(lambda index: self.render(index, image_hw, span), image_hw, span, start, stride)

    def sequence(self, num_frames: int = 8, image_hw: tuple[int, int] = (112, 112), span: int | None = None) -> dict:
        """Frames 0..S-1 stacked: the keys of ``render`` with a leading [S] axis; ``span``
        defaults to S (the trajectory once)."""
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        span = num_frames if span is None else span
        frames = [self.render(i, image_hw, span) for i in range(num_frames)]
        return {key: np.stack([f[key] for f in frames]) for key in frames[0]}


def _free(layout: Layout, geom: Geometry, points: np.ndarray, margin: float) -> np.ndarray:
    """``ProceduralScene.is_free`` in scene coordinates."""
    points = np.asarray(points, np.float64)
    in_room = np.zeros(len(points), bool)
    for room in layout.rooms:
        in_room |= np.all((points > np.array(room.lo)) & (points < np.array(room.hi)), axis=-1)
    ok = in_room & ~_inside_solids(layout, points)
    if margin > 0 and ok.any():
        sel = np.flatnonzero(ok)
        origin = np.repeat(points[sel], len(_PROBES), axis=0)
        direction = np.tile(_PROBES, (len(sel), 1))
        t = cast_rays(geom, origin, direction).t.reshape(len(sel), len(_PROBES))
        ok[sel] = t.min(axis=1) >= margin
    return ok


def procedural_scene(
    seed: int = 0,
    num_frames: int = 8,
    image_hw: tuple[int, int] = (112, 112),
    trajectory: str = "walk",
    rooms: int | None = None,
    span: int | None = None,
) -> dict:
    """Render frames 0..S-1 of ``ProceduralScene.from_seed(seed, trajectory, rooms)``.

    Args:
        seed: scene seed (layout, objects, materials, lighting, trajectory details).
        num_frames: S >= 1.
        image_hw: (H, W), positive multiples of 14.
        trajectory: one of ``TRAJECTORIES``.
        rooms: 1 to 3 connected rooms (default drawn from the seed: 2 or 3).
        span: frames per pass / turn of the trajectory (default S: the trajectory once).

    Returns:
        dict with ``images`` [S, H, W, 3] float32 in [0, 1], ``depth`` [S, H, W] float32
        (> 0), ``extrinsic`` [S, 3, 4] float32 camera-from-world (frame 0 = ``[I | 0]``),
        ``intrinsic`` [S, 3, 3] float32, ``points`` [S, H, W, 3] float32 world points.
    """
    return ProceduralScene.from_seed(seed, trajectory, rooms).sequence(num_frames, image_hw, span)


def procedural_frames(
    seed: int = 0,
    image_hw: tuple[int, int] = (112, 112),
    trajectory: str = "walk",
    rooms: int | None = None,
    span: int = PROCEDURAL_SPAN,
    start: int = 0,
    stride: int = 1,
) -> Iterator[tuple[int, dict]]:
    """Endless lazy stream ``(index, frame)`` of the procedural scene of ``seed`` (frames without
    the leading axis; see ``ProceduralScene.render``); frame ``i`` is frame ``i`` of
    ``procedural_scene(seed, n, image_hw, trajectory, rooms, span)`` for any ``n > i``."""
    yield from ProceduralScene.from_seed(seed, trajectory, rooms).frames(image_hw, span, start, stride)
