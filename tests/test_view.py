"""The live 3-D view (xsv_jax.io.view, xsv-stream --view): the view class and its sliders, the CLI
feeding it, and (marker ``browser``) the page rendered by headless Chromium showing the points."""

import json
import pathlib
import subprocess
import sys
import urllib.request

import numpy as np
import pytest
from PIL import Image

from conftest import REPO_ROOT, count_calls, in_ci
from xsv_jax.cli import stream as cli

pytest.importorskip("viser", reason="the view extra (viser) is not installed")
sys.path.insert(0, str(REPO_ROOT / "tools"))
import view_screenshot

from xsv_jax.io.view import LiveView, camera_pose, confident, frustum_fov, subsample_frame

CHROMIUM = view_screenshot.CHROMIUM
H, W = 30, 40
RED = (255, 0, 0)


def rotation(axis, angle: float) -> np.ndarray:
    """Rodrigues: the rotation by ``angle`` about ``axis``."""
    k = np.asarray(axis, np.float64) / max(np.linalg.norm(axis), 1e-300)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def synthetic_frame(i: int, colour=RED):
    """A plane of points 3 units in front of a camera shifted by 0.1 * i along x, and its camera."""
    u, v = np.meshgrid(np.linspace(-1.0, 1.0, W), np.linspace(-0.75, 0.75, H))
    points = np.stack([u + 0.1 * i, v, np.full_like(u, 3.0)], -1).astype(np.float32)
    conf = (1.0 + np.arange(H * W, dtype=np.float32)).reshape(H, W)
    image = np.zeros((H, W, 3), np.uint8)
    image[...] = colour
    extrinsic = np.concatenate([np.eye(3), [[-0.1 * i], [0.0], [0.0]]], 1).astype(np.float32)
    intrinsic = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]], np.float32)
    return points, conf, image, extrinsic, intrinsic


@pytest.fixture
def view():
    v = LiveView(port=0, points_per_frame=500)
    yield v
    v.close()


def test_helpers():
    rng = np.random.default_rng(0)
    points, conf, image, extrinsic, intrinsic = synthetic_frame(0)
    points[0, 0] = np.nan
    xyz, rgb, c = subsample_frame(points, conf, image, 100, rng)
    assert xyz.shape == (100, 3) and rgb.shape == (100, 3) and c.shape == (100,) and np.isfinite(xyz).all()
    assert (rgb == RED).all()
    xyz, _, _ = subsample_frame(points, conf, image.astype(np.float32) / 255, 10**6, rng)
    assert len(xyz) == H * W - 1  # all finite points when fewer than n
    with pytest.raises(ValueError, match="same pixels"):
        subsample_frame(points, conf[:-1], image, 10, rng)
    assert confident(np.arange(10.0), 50).sum() == 5 and confident(np.arange(10.0), 0).all()
    # camera-from-world [R | t] -> camera centre -R^T t and the rotation R^T as a quaternion
    for angle in (0.3, np.pi / 2, np.pi - 1e-9, np.pi):  # both branches of the conversion
        for axis in np.eye(3):
            rot = rotation(axis, angle) @ rotation([1.0, 1.0, 0.0], 0.2)
            wxyz, centre = camera_pose(np.concatenate([rot, [[1.0], [2.0], [3.0]]], 1))
            np.testing.assert_allclose(centre, -rot.T @ [1.0, 2.0, 3.0], atol=1e-12)
            np.testing.assert_allclose(
                rotation(wxyz[1:], 2 * np.arctan2(np.linalg.norm(wxyz[1:]), wxyz[0])), rot.T, atol=1e-9
            )
    fov, aspect = frustum_fov(intrinsic, (H, W))
    assert fov == pytest.approx(2 * np.arctan(H / 2 / 30.0)) and aspect == W / H


def test_view_accepts_frames_and_sliders_filter(view):
    with urllib.request.urlopen(view.url, timeout=10) as page:  # the page is served
        assert page.status == 200 and b"<html" in page.read().lower()
    assert view.url.startswith("http://127.0.0.1:")
    for i in range(3):
        view.add_frame(*synthetic_frame(i), frame_index=10 + i)
    assert [f.index for f in view.frames] == [10, 11, 12] and all(len(f.xyz) == 500 for f in view.frames)
    assert view.shown == 3 and view.frame_slider.max == 3 and view.frame_slider.value == 3  # follows the stream
    assert view.visible_points() == 3 * 250  # the initial 50th percentile
    sent = [len(f.cloud.points) for f in view.frames]
    assert sent == [250] * 3

    view.conf_slider.value = 90.0  # as the GUI does: its callback filters
    assert view.conf_percentile == 90.0 and view.visible_points() == 3 * 50
    assert [len(f.cloud.points) for f in view.frames] == [50] * 3

    view.frame_slider.value = 1  # the scrubber: only the first frame
    assert view.shown == 1 and view.visible_points() == 50
    assert [f.cloud.visible for f in view.frames] == [True, False, False]
    assert [f.frustum.visible for f in view.frames] == [True, False, False]
    view.add_frame(*synthetic_frame(3))  # scrubbed back: new frames stay hidden
    assert view.shown == 1 and not view.frames[3].cloud.visible and view.frame_slider.max == 4
    view.frame_slider.value = 4
    assert all(f.cloud.visible and f.frustum.visible for f in view.frames)
    view.add_frame(*synthetic_frame(4))  # at the newest again: follows
    assert view.shown == 5 and view.frames[4].cloud.visible


def test_view_rejects_bad_settings():
    with pytest.raises(ValueError, match="points_per_frame"):
        LiveView(port=0, points_per_frame=0)
    with pytest.raises(ValueError, match="conf_percentile"):
        LiveView(port=0, conf_percentile=100)
    with pytest.raises(OSError, match="unknown host"):
        LiveView("no-such-host.invalid", port=0)


def test_cli_feeds_the_view(tmp_path, monkeypatch, capsys):
    added = count_calls(monkeypatch, LiveView, "add_frame")
    closed = count_calls(monkeypatch, LiveView, "close")
    waited = {"n": 0}
    monkeypatch.setattr(cli, "wait_for_interrupt", lambda: waited.update(n=waited["n"] + 1))  # no Ctrl-C to wait for
    out = tmp_path / "out"
    rc = cli.main(
        [
            "--out",
            str(out),
            "--frames",
            "3",
            "--random-weights",
            "--size",
            "84",
            "--no-progress",
            "--view",
            "--view-port",
            "0",
            "--view-points",
            "300",
        ]
    )
    printed = capsys.readouterr().out
    assert rc == 0
    assert added["n"] == 3 and waited["n"] == 1 and closed["n"] == 1
    assert "live view: http://127.0.0.1:" in printed and "stays up" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["view"]["frames"] == 3 and summary["view"]["points_per_frame"] == 300
    assert summary["view"]["url"].startswith("http://127.0.0.1:")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--view-port", "70000"], "--view-port must be in [0, 65535]"),
        (["--view-points", "0"], "--view-points must be >= 1"),
        (["--view-host", "no-such-host.invalid"], "--view: cannot serve on no-such-host.invalid"),
    ],
)
def test_cli_view_errors_are_one_line(tmp_path, capsys, argv, message):
    rc = cli.main(["--out", str(tmp_path / "out"), "--frames", "1", "--no-progress", "--view", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.strip().splitlines() == [f"xsv-stream: error: {err.strip().split('error: ', 1)[1]}"]
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "out" / "frames").exists()


def test_cli_view_without_viser(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "viser", None)  # import viser -> ImportError
    rc = cli.main(["--out", str(tmp_path / "out"), "--view", "--no-progress"])
    assert rc == 2 and "--view needs viser: pip install viser" in capsys.readouterr().err


# ----------------------------------------------------------------------------- in a real browser


def red_pixels(png: pathlib.Path) -> int:
    """Pixels of the points' colour (red; lighter while the page fades new points in) in a screenshot."""
    r, g, b = np.moveaxis(np.asarray(Image.open(png).convert("RGB")).astype(int), -1, 0)
    return int(((r > 150) & (r > g + 60) & (r > b + 60)).sum())


def screenshot(url: str, tmp_path: pathlib.Path, name: str) -> pathlib.Path:
    """The page at ``url`` rendered by headless Chromium (software WebGL) as ``tmp_path/name``."""
    return view_screenshot.screenshot(url, tmp_path / name, tmp_path / ("profile-" + name))


@pytest.mark.browser
@pytest.mark.skipif(
    not CHROMIUM.exists() and not in_ci(),
    reason="needs /usr/bin/chromium (apt-get install chromium; CI installs it and fails without it)",
)
def test_page_shows_the_points_in_chromium(view, tmp_path):
    empty = red_pixels(screenshot(view.url, tmp_path, "empty.png"))
    for i in range(4):
        view.add_frame(*synthetic_frame(i))
    shown = red_pixels(screenshot(view.url, tmp_path, "points.png"))
    assert shown > empty + 5000, (empty, shown)  # the points fill a good part of the canvas
    view.frame_slider.value = 0  # scrubbed to no frame: the points go
    hidden = red_pixels(screenshot(view.url, tmp_path, "scrubbed.png"))
    assert hidden < empty + 0.1 * (shown - empty), (empty, shown, hidden)


def _drawn_pixels(png: pathlib.Path) -> int:
    """Pixels that are not the page's white background, in the canvas left of the GUI panel."""
    rgb = np.asarray(Image.open(png).convert("RGB")).astype(int)[150:, : int(0.55 * 800)]
    return int((rgb.min(axis=-1) < 200).sum())


@pytest.mark.slow  # streams the shipped model through the view in a child process (~1 min)
@pytest.mark.browser
@pytest.mark.skipif(
    not CHROMIUM.exists() and not in_ci(),
    reason="needs /usr/bin/chromium (apt-get install chromium; CI installs it and fails without it)",
)
def test_the_screenshot_tool_shows_the_stream(view, tmp_path):
    """tools/view_screenshot.py (the model card's pictures): make stream's run fed to the view, on
    a page with more drawn than an empty view's."""
    empty = _drawn_pixels(screenshot(view.url, tmp_path, "empty.png"))
    png = tmp_path / "stream.png"
    tool = REPO_ROOT / "tools" / "view_screenshot.py"
    done = subprocess.run(
        [sys.executable, str(tool), "--frames", "4", "--out", str(png)], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "4 frames of the built-in scene" in done.stdout
    assert _drawn_pixels(png) > empty + 3000, (empty, _drawn_pixels(png))
