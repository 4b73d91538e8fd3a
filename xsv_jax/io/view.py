"""A live 3-D view of a stream in the browser: ``xsv-stream --view``.

:class:`LiveView` serves a page with `viser <https://viser.studio>`_ (the ``view`` extra) on
``http://127.0.0.1:8080`` by default, and is fed each frame's outputs as the stream produces
them (:meth:`LiveView.add_frame`). The page shows the point cloud and the camera frusta growing
frame by frame, with two GUI sliders:

* **confidence percentile**: each frame shows its points whose ``world_points_conf`` is at or
  above that percentile of the frame's own confidences (so the frames already shown do not
  change as new ones arrive);
* **frames shown**: show frames up to this one (a scrubber); while it sits at the newest frame
  it follows the stream.

Each frame sends only its own points, subsampled to ``points_per_frame`` (default 2,000), so
the browser stays responsive; the view holds those samples (about 40 KB a frame) to re-filter
them when a slider moves. The world frame is the first streamed camera's (OpenCV: x right, y
down, z forward), so the page's up direction is -y.
"""

from __future__ import annotations

import dataclasses
import inspect
import socket
import threading
from typing import Any, Optional

import numpy as np

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "POINTS_PER_FRAME",
    "LiveView",
    "camera_pose",
    "check_bindable",
    "confident",
    "frustum_fov",
    "subsample_frame",
]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
POINTS_PER_FRAME = 2000
FRUSTUM_COLOR = (40, 90, 200)


def subsample_frame(
    world_points: np.ndarray, conf: np.ndarray, image: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(xyz [k,3] float32, rgb [k,3] uint8, conf [k] float32)``: at most ``n`` of a frame's
    finite points, drawn uniformly without replacement.

    ``world_points`` is ``[H, W, 3]``, ``conf`` ``[H, W]`` and ``image`` ``[H, W, 3]`` (uint8, or
    floats in [0, 1]).
    """
    xyz = np.asarray(world_points, np.float32).reshape(-1, 3)
    c = np.asarray(conf, np.float32).reshape(-1)
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    rgb = img.reshape(-1, 3)
    if not len(xyz) == len(c) == len(rgb):
        raise ValueError(
            f"world_points {np.shape(world_points)}, conf {np.shape(conf)} and image "
            f"{np.shape(image)} do not describe the same pixels"
        )
    ok = np.flatnonzero(np.isfinite(xyz).all(-1) & np.isfinite(c))
    if len(ok) > n:
        ok = np.sort(rng.choice(ok, size=n, replace=False))
    return xyz[ok], rgb[ok], c[ok]


def confident(conf: np.ndarray, percentile: float) -> np.ndarray:
    """The mask of confidences at or above their own ``percentile`` (all of them at 0)."""
    if conf.size == 0 or percentile <= 0:
        return np.ones(conf.shape, bool)
    return conf >= np.percentile(conf, percentile)


def camera_pose(extrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(wxyz, position)`` of a camera-from-world ``[3, 4]`` extrinsic: the camera-to-world
    rotation as a unit quaternion (w first) and the camera centre."""
    e = np.asarray(extrinsic, np.float64)
    rot = e[:3, :3].T
    position = -rot @ e[:3, 3]
    return _quaternion_wxyz(rot), position


def _quaternion_wxyz(r: np.ndarray) -> np.ndarray:
    """A rotation matrix as a unit quaternion ``(w, x, y, z)`` (Shepperd's method)."""
    t = np.trace(r)
    if t > 0:
        s = 2.0 * np.sqrt(t + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-12))
        q = [0.0] * 4
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def frustum_fov(intrinsic: np.ndarray, image_hw) -> tuple[float, float]:
    """``(vertical field of view in radians, width / height)`` of a pinhole camera."""
    h, w = (int(x) for x in image_hw)
    fy = float(np.asarray(intrinsic)[1, 1])
    return 2.0 * float(np.arctan2(h / 2.0, fy)), w / h


def check_bindable(host: str) -> None:
    """Raises OSError unless a server can listen on ``host`` (viser would otherwise retry port
    after port forever on an address that is not this machine's)."""
    try:
        infos = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise OSError(f"unknown host {host!r} ({err.strerror})") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind(address)
        except OSError as err:
            raise OSError(f"{host} is not an address of this machine ({err.strerror})") from None


@dataclasses.dataclass
class _Frame:
    index: int
    xyz: np.ndarray
    rgb: np.ndarray
    conf: np.ndarray
    cloud: Any = None
    frustum: Any = None


class LiveView:
    """A viser server showing a stream's points and cameras as they come.

    Args:
      host, port: where to serve (default ``127.0.0.1:8080``; port 0: any free port; a taken
        port: viser tries the next ones). :attr:`url` is where it ended up.
      points_per_frame: points kept and sent per frame.
      conf_percentile: the confidence slider's initial value.
      seed: the subsampling's random seed.
      server: an existing ``viser.ViserServer`` to draw into (then ``host`` / ``port`` are unused).
    Raises:
      ImportError: viser is not installed (``pip install viser``, the ``view`` extra).
      OSError: ``host`` is unknown or not an address of this machine.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        points_per_frame: int = POINTS_PER_FRAME,
        conf_percentile: float = 50.0,
        seed: int = 0,
        server=None,
    ):
        if points_per_frame < 1:
            raise ValueError(f"points_per_frame must be >= 1, got {points_per_frame}")
        if not 0.0 <= conf_percentile < 100.0:
            raise ValueError(f"conf_percentile must be in [0, 100), got {conf_percentile}")
        try:
            import viser
        except ImportError as err:
            raise ImportError("the live view needs viser: pip install viser (the view extra)") from err
        if server is None:
            check_bindable(host)
            server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server = server
        self.points_per_frame = int(points_per_frame)
        self.frames: list[_Frame] = []
        self.conf_percentile = float(conf_percentile)
        self.shown = 0
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._scale: Optional[float] = None
        self._shading = (
            {"point_shading": "flat"}
            if "point_shading" in inspect.signature(self.server.scene.add_point_cloud).parameters
            else {}
        )
        self.server.scene.set_up_direction("-y")
        gui = self.server.gui
        self.conf_slider = gui.add_slider(
            "confidence percentile", min=0.0, max=99.0, step=1.0, initial_value=self.conf_percentile
        )
        self.frame_slider = gui.add_slider("frames shown", min=0, max=0, step=1, initial_value=0)
        self.info = gui.add_markdown("waiting for the first frame")
        self.conf_slider.on_update(lambda _event: self.set_conf_percentile(self.conf_slider.value))
        self.frame_slider.on_update(lambda _event: self.show_frames(self.frame_slider.value))

    @property
    def url(self) -> str:
        """The page's address."""
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.server.get_port()}"

    def add_frame(
        self,
        world_points: np.ndarray,
        conf: np.ndarray,
        image: np.ndarray,
        extrinsic: np.ndarray,
        intrinsic: np.ndarray,
        frame_index: Optional[int] = None,
    ) -> None:
        """Adds one frame: its points (``[H, W, 3]``, subsampled), confidences ``[H, W]``, colours
        (``image [H, W, 3]``) and camera (camera-from-world ``extrinsic [3, 4]``, ``intrinsic [3, 3]``).
        """
        h, w = np.shape(conf)[:2]
        xyz, rgb, c = subsample_frame(world_points, conf, image, self.points_per_frame, self._rng)
        with self._lock:
            position = len(self.frames)
            frame = _Frame(int(frame_index if frame_index is not None else position), xyz, rgb, c)
            if self._scale is None:
                self._start_view(xyz, extrinsic)
            wxyz, center = camera_pose(extrinsic)
            fov, aspect = frustum_fov(intrinsic, (h, w))
            frame.frustum = self.server.scene.add_camera_frustum(
                f"/cameras/{position:06d}",
                fov=fov,
                aspect=aspect,
                scale=0.05 * self._scale,
                color=FRUSTUM_COLOR,
                wxyz=wxyz,
                position=center,
            )
            self.frames.append(frame)
            self._draw(position)
            following = self.shown == position
            self.frame_slider.max = len(self.frames)
            if following:
                self.frame_slider.value = len(self.frames)
                self.show_frames(len(self.frames))
            else:
                self._set_visible(position, False)
            self.info.content = f"{len(self.frames)} frames (last: source frame {frame.index})"

    def set_conf_percentile(self, percentile: float) -> None:
        """Shows, in every frame, the points at or above this percentile of its confidences."""
        with self._lock:
            self.conf_percentile = float(percentile)
            for i in range(len(self.frames)):
                self._draw(i)
                self._set_visible(i, i < self.shown)

    def show_frames(self, count: int) -> None:
        """Shows the first ``count`` frames (points and cameras) and hides the rest."""
        with self._lock:
            self.shown = int(max(0, min(count, len(self.frames))))
            for i in range(len(self.frames)):
                self._set_visible(i, i < self.shown)

    def visible_points(self) -> int:
        """How many points the page shows now (with both sliders applied)."""
        with self._lock:
            return int(sum(int(confident(f.conf, self.conf_percentile).sum()) for f in self.frames[: self.shown]))

    def clear(self) -> None:
        """Removes every frame (points and cameras) for a new stream; the sliders stay."""
        with self._lock:
            for frame in self.frames:
                for node in (frame.cloud, frame.frustum):
                    if node is not None:
                        node.remove()
            self.frames = []
            self.shown = 0
            self._scale = None
            self.frame_slider.max = 0
            self.frame_slider.value = 0
            self.info.content = "waiting for the first frame"

    def close(self) -> None:
        """Stops the server."""
        self.server.stop()

    def _start_view(self, xyz: np.ndarray, extrinsic: np.ndarray) -> None:
        """Sizes points and cameras from the first frame, and looks at it from behind its camera."""
        wxyz, center = camera_pose(extrinsic)
        target = np.median(xyz, axis=0) if len(xyz) else center + np.asarray(extrinsic)[2, :3]
        distance = float(np.linalg.norm(target - center)) or 1.0
        self._scale = distance
        camera = getattr(self.server, "initial_camera", None)
        if camera is not None:
            forward, down = np.asarray(extrinsic, np.float64)[2, :3], np.asarray(extrinsic, np.float64)[1, :3]
            camera.position = tuple(center - 0.6 * distance * forward - 0.4 * distance * down)
            camera.look_at = tuple(target)
            if hasattr(camera, "up"):
                camera.up = tuple(-down)

    def _draw(self, i: int) -> None:
        """(Re)sends frame ``i``'s points kept by the confidence slider."""
        f = self.frames[i]
        keep = confident(f.conf, self.conf_percentile)
        f.cloud = self.server.scene.add_point_cloud(
            f"/points/{i:06d}", points=f.xyz[keep], colors=f.rgb[keep], point_size=0.01 * self._scale, **self._shading
        )

    def _set_visible(self, i: int, visible: bool) -> None:
        f = self.frames[i]
        for handle in (f.cloud, f.frustum):
            if handle is not None and handle.visible != visible:
                handle.visible = visible
