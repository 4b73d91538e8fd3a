"""Camera trajectories through a ``Layout``, defined for every frame index (any length).

Kinds (``KINDS``):

* ``walk``: forward through the rooms along a smooth spline (room 0's far side, through every
  doorway, to the last room's far side), looking along the path (its chord over 1.6 m, so
  corners turn the view smoothly) with a slight downward pitch.
  The camera runs the path in ``span`` frames, then back (walking backwards), and so on.
* ``orbit``: around a point in room 0's free zone, looking at it; one turn per ``span`` frames.
* ``handheld``: ``walk`` plus small smooth perturbations of position (centimetres) and
  rotation (about a degree), sums of sinusoids of the frame index.
* ``fast_turns``: ``walk`` positions with the view yawed away from the path by 30 to 100
  degrees, to the other side every 8 frames (frames 0, 8, 16, ... start a turn), each turn
  done within 3 frames.
* ``revisit``: a figure-of-eight loop through the first doorway: from room 0 into room 1, round
  and back through the doorway into room 0, round again to the start; one loop per ``span``
  frames, so frame ``i + span`` has the pose of frame ``i``.

Poses are camera-from-scene ``[R | t]``; the rotation is yaw about the vertical axis, then
pitch, then roll (OpenCV axes, y down), as in ``xsv_jax.scene.camera_pose``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xsv_jax.scenes.layout import Layout

__all__ = ["KINDS", "Trajectory", "make_trajectory", "rotation"]

KINDS = ("walk", "orbit", "handheld", "fast_turns", "revisit")
_TURN_PERIOD = 8
_TURN_FRAMES = 3


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-scene rotation [3, 3]: ``R_y(yaw) @ R_x(pitch) @ R_z(roll)``."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return ry @ rx @ rz


def _phase(index: int, span: int) -> float:
    """Position in [0, 1] along a back-and-forth path of ``span`` frames (a triangle wave)."""
    if span <= 1:
        return 0.0
    lap, rest = divmod(index, span - 1)
    s = rest / (span - 1)
    return 1.0 - s if lap % 2 else s


def _catmull_rom(points: np.ndarray, samples: int = 48) -> np.ndarray:
    """Centripetal Catmull-Rom spline through ``points`` [P, 2] -> dense polyline [Q, 2]."""
    ext = np.concatenate([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])
    out = []
    for i in range(1, len(ext) - 2):
        p0, p1, p2, p3 = ext[i - 1 : i + 3]
        t0 = 0.0
        t1 = t0 + max(np.linalg.norm(p1 - p0), 1e-6) ** 0.5
        t2 = t1 + max(np.linalg.norm(p2 - p1), 1e-6) ** 0.5
        t3 = t2 + max(np.linalg.norm(p3 - p2), 1e-6) ** 0.5
        t = np.linspace(t1, t2, samples, endpoint=False)[:, None]
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    out.append(points[-1:])
    return np.concatenate(out)


def _resample(poly: np.ndarray, num: int = 1025) -> np.ndarray:
    """``poly`` [Q, 2] resampled to ``num`` points evenly spaced by arc length."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=-1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    at = np.linspace(0, arc[-1], num)
    return np.stack([np.interp(at, arc, poly[:, 0]), np.interp(at, arc, poly[:, 1])], axis=-1)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A camera trajectory of one of ``KINDS`` (see the module docstring).

    ``path`` [K, 2]: the walk's (x, z) polyline, evenly spaced by arc length (walk, handheld,
    fast_turns); ``eye``: the eye's y; ``pitch``: base pitch (radians, < 0 looks down);
    ``orbit``: (x, z, radius, target y, start angle); ``loop``: door centre (x, z), along-axis
    unit (x, z), lateral unit (x, z), length, width, start angle; ``jitter`` [6, 3, 3]:
    (amplitude, cycles per frame, phase) of 3 sinusoids for x, y, z, yaw, pitch, roll;
    ``turn_seed``: seed of the fast turns' angles.
    """

    kind: str
    eye: float
    pitch: float
    path: np.ndarray | None = None
    orbit: tuple | None = None
    loop: tuple | None = None
    jitter: np.ndarray | None = None
    turn_seed: int = 0

    def _walk(self, index: int, span: int):
        s = _phase(index, span) * (len(self.path) - 1)
        i = min(int(s), len(self.path) - 2)
        f = s - i
        xz = self.path[i] * (1 - f) + self.path[i + 1] * f
        window = max(2, int(0.8 / max(float(np.linalg.norm(self.path[1] - self.path[0])), 1e-9)))
        j0, j1 = max(i - window, 0), min(i + 1 + window, len(self.path) - 1)  # the chord over +-0.8 m
        tangent = self.path[j1] - self.path[j0]
        yaw = np.arctan2(tangent[0], tangent[1])
        wave = 2 * np.pi * _phase(index, span)
        center = np.array([xz[0], self.eye + 0.03 * np.sin(4 * wave), xz[1]])
        return center, yaw, self.pitch + 0.04 * np.sin(2 * wave), 0.02 * np.sin(3 * wave)

    def _turn_offset(self, index: int) -> float:
        """Yaw added by ``fast_turns`` at frame ``index`` (radians)."""

        def target(k: int) -> float:
            if k < 0:
                return 0.0
            rng = np.random.default_rng([self.turn_seed, k])
            return (-1) ** k * np.deg2rad(rng.uniform(30.0, 100.0))

        k, rest = divmod(index, _TURN_PERIOD)
        u = min(rest / _TURN_FRAMES, 1.0)
        u = u * u * (3 - 2 * u)
        return target(k - 1) * (1 - u) + target(k) * u

    def base_state(self, index: int, span: int):
        """(centre [3], yaw, pitch, roll) of frame ``index`` without the hand-held perturbation."""
        if self.kind in ("walk", "handheld", "fast_turns"):
            center, yaw, pitch, roll = self._walk(index, span)
            if self.kind == "fast_turns":
                yaw = yaw + self._turn_offset(index)
            return center, yaw, pitch, roll
        if self.kind == "orbit":
            cx, cz, radius, target_y, start = self.orbit
            theta = start + 2 * np.pi * index / max(span, 1)
            center = np.array([cx + radius * np.sin(theta), self.eye, cz + radius * np.cos(theta)])
            forward = np.array([cx, target_y, cz]) - center
            yaw = np.arctan2(forward[0], forward[2])
            pitch = np.arcsin(-forward[1] / np.linalg.norm(forward))
            return center, yaw, pitch, 0.0
        if self.kind == "revisit":
            door, along, lateral, length, width, start = self.loop
            theta = start + 2 * np.pi * index / max(span, 1)
            xz = (
                np.array(door)
                + np.array(along) * length * np.sin(theta)
                + np.array(lateral) * (width / 2) * np.sin(2 * theta)
            )
            tangent = np.array(along) * length * np.cos(theta) + np.array(lateral) * width * np.cos(2 * theta)
            yaw = np.arctan2(tangent[0], tangent[1])
            wave = theta - start
            return np.array([xz[0], self.eye, xz[1]]), yaw, self.pitch + 0.03 * np.sin(2 * wave), 0.0
        raise ValueError(f"unknown trajectory kind {self.kind!r}; known: {', '.join(KINDS)}")

    def state(self, index: int, span: int):
        """(centre [3], yaw, pitch, roll) of frame ``index`` (>= 0) for ``span`` frames a pass."""
        center, yaw, pitch, roll = self.base_state(index, span)
        if self.kind == "handheld":
            amp, freq, phase = self.jitter[..., 0], self.jitter[..., 1], self.jitter[..., 2]
            offset = np.sum(amp * np.sin(2 * np.pi * freq * index + phase), axis=-1)  # [6]
            center = center + offset[:3]
            yaw, pitch, roll = yaw + offset[3], pitch + offset[4], roll + offset[5]
        return center, yaw, pitch, roll

    def pose(self, index: int, span: int, base: bool = False) -> np.ndarray:
        """Camera-from-scene ``[R | t]`` [3, 4] float64 of frame ``index``; ``base``: without the
        hand-held perturbation."""
        center, yaw, pitch, roll = (self.base_state if base else self.state)(index, span)
        rot = rotation(yaw, pitch, roll).T
        return np.concatenate([rot, (-rot @ center)[:, None]], axis=1)


# ----------------------------------------------------------------------------- construction


def _zone(layout: Layout, k: int) -> tuple[np.ndarray, np.ndarray]:
    return layout.rooms[k].free_zone()


def _walk_points(layout: Layout, rng: np.random.Generator) -> np.ndarray:
    """Waypoints (x, z) [P, 2] of the walk: room 0's far side, through each doorway, onwards."""
    rooms, doors = layout.rooms, layout.doors
    if not doors:
        lo, hi = _zone(layout, 0)
        a = lo + (hi - lo) * np.array([rng.uniform(0.1, 0.9), 0.05])
        b = lo + (hi - lo) * np.array([rng.uniform(0.1, 0.9), 0.5])
        c = lo + (hi - lo) * np.array([rng.uniform(0.1, 0.9), 0.95])
        return np.stack([a, b, c])
    pts = []

    def end_point(k: int, door, away: bool) -> np.ndarray:
        lo, hi = _zone(layout, k)
        i = 0 if door.axis == 0 else 1
        p = lo + (hi - lo) * rng.uniform(0.2, 0.8, size=2)
        toward_far = -door.sign if away else door.sign
        p[i] = (lo[i] + 0.1) if toward_far < 0 else (hi[i] - 0.1)
        return p

    pts.append(end_point(0, doors[0], away=True))
    for k, door in enumerate(doors):
        c = np.array([door.center[0], door.center[2]])
        n = np.zeros(2)
        n[0 if door.axis == 0 else 1] = door.sign
        pts += [c - n * (rooms[k].band + 0.35), c - n * 0.45, c + n * 0.45, c + n * (rooms[k + 1].band + 0.35)]
        if k + 1 < len(doors):
            lo, hi = _zone(layout, k + 1)
            pts.append((lo + hi) / 2)
    pts.append(end_point(len(rooms) - 1, doors[-1], away=False))
    return np.stack(pts)


def make_trajectory(kind: str, layout: Layout, rng: np.random.Generator, is_free, turn_seed: int = 0):
    """A ``kind`` trajectory in ``layout`` whose camera centres keep clear of every surface
    (``is_free(points [N, 3]) -> bool [N]``, checked at 256 frames of one pass), or ``None`` if
    the draw does not fit (the caller draws another layout)."""
    if kind not in KINDS:
        raise ValueError(f"unknown trajectory kind {kind!r}; known: {', '.join(KINDS)}")
    eye = -rng.uniform(1.35, 1.65)
    pitch = -rng.uniform(0.04, 0.16)
    candidates = []
    if kind in ("walk", "handheld", "fast_turns"):
        path = _resample(_catmull_rom(_walk_points(layout, rng)))
        jitter = None
        if kind == "handheld":
            amp = np.concatenate([rng.uniform(0.004, 0.012, size=(3, 3)), rng.uniform(0.002, 0.006, size=(3, 3))])
            jitter = np.stack(
                [amp, rng.uniform(0.02, 0.15, size=(6, 3)), rng.uniform(0, 2 * np.pi, size=(6, 3))], axis=-1
            )
        candidates.append(Trajectory(kind, eye, pitch, path=path, jitter=jitter, turn_seed=turn_seed))
    elif kind == "orbit":
        lo, hi = _zone(layout, 0)
        center = (lo + hi) / 2
        for scale in (1.0, 0.8, 0.6):
            radius = scale * 0.9 * float(np.min(hi - lo)) / 2
            target_y, start = eye + rng.uniform(0.3, 0.7), rng.uniform(0, 2 * np.pi)
            candidates.append(Trajectory(kind, eye, pitch, orbit=(center[0], center[1], radius, target_y, start)))
    else:  # revisit
        if not layout.doors:
            raise ValueError("the revisit trajectory needs at least 2 rooms")
        door = layout.doors[0]
        i = 0 if door.axis == 0 else 1
        c = np.array([door.center[0], door.center[2]])
        along, lateral = np.zeros(2), np.zeros(2)
        along[i], lateral[1 - i] = door.sign, 1.0
        (lo0, hi0), (lo1, hi1) = _zone(layout, 0), _zone(layout, 1)
        depth0 = (c[i] - lo0[i]) if door.sign > 0 else (hi0[i] - c[i])
        depth1 = (hi1[i] - c[i]) if door.sign > 0 else (c[i] - lo1[i])
        side = min(c[1 - i] - lo0[1 - i], hi0[1 - i] - c[1 - i], c[1 - i] - lo1[1 - i], hi1[1 - i] - c[1 - i])
        length = 0.92 * min(depth0, depth1)
        for scale in (1.0, 0.7, 0.5, 0.35):
            width = scale * 2 * 0.9 * max(side, 0.05)
            candidates.append(
                Trajectory(
                    kind, eye, pitch, loop=(tuple(c), tuple(along), tuple(lateral), length, width, 1.5 * np.pi + 0.6)
                )
            )
    for traj in candidates:
        centers = np.stack([traj.state(i, 256)[0] for i in range(256)])
        if kind == "handheld":  # the perturbation is a function of the frame index: check more of it
            centers = np.concatenate([centers, np.stack([traj.state(i, 64)[0] for i in range(256)])])
        if np.all(is_free(centers)):
            return traj
    return None
