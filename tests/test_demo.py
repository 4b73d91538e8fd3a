"""xsv-demo: an upload streamed into the live view, the downloads (GLB, PLY, trajectory) at the
confidence slider's percentile, bounded uploads, and one-line errors."""

import asyncio
import io
import json
import pathlib
import subprocess
import time
import urllib.request
import zipfile

import numpy as np
import pytest
from PIL import Image

from conftest import in_ci

pytest.importorskip("viser", reason="the view extra (viser) is not installed")
trimesh = pytest.importorskip("trimesh")

import xsv_jax  # noqa: E402
from xsv_jax.cli import cache_config  # noqa: E402
from xsv_jax.cli import demo as demo_cli  # noqa: E402
from xsv_jax.io.pointcloud import read_ply  # noqa: E402
from xsv_jax.io.trajectory import read_tum  # noqa: E402

FRAMES = 3


def _pngs():
    rng = np.random.default_rng(5)
    return [Image.fromarray(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)) for _ in range(FRAMES)]


def _gif() -> bytes:
    frames, buf = _pngs(), io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=40, loop=0)
    return buf.getvalue()


def _zip() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for i, img in enumerate(_pngs()):
            png = io.BytesIO()
            img.save(png, format="PNG")
            z.writestr(f"clip/../{i:03d}.png", png.getvalue())  # a path: only the base name is used
        z.writestr("readme.txt", "not an image")
    return buf.getvalue()


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    config = xsv_jax.ModelConfig.tiny().replace(track_head=None)
    d = demo_cli.Demo(
        xsv_jax.random_params(config, 0),
        config,
        cache_config(),
        size=42,
        port=0,
        work_dir=tmp_path_factory.mktemp("demo"),
        max_upload_bytes=1 << 20,
        model_info={"weights": "random", "random": True, "precision": "float32"},
    )
    yield d
    d.close()


@pytest.mark.slow
def test_upload_streams_into_the_view_and_downloads(demo):
    assert all(b.disabled for b in demo.download_buttons.values())
    with pytest.raises(demo_cli.DemoError, match="nothing streamed yet"):
        demo.export("points.ply")
    summary = demo.process("clip.gif", _gif())
    assert summary["frames"] == FRAMES and len(demo.view.frames) == FRAMES
    assert not any(b.disabled for b in demo.download_buttons.values()) and "3 frames" in demo.status.content
    stamps, extr = read_tum(io.StringIO(demo.export("trajectory.txt").decode()))
    assert stamps.tolist() == [0, 1, 2]
    np.testing.assert_allclose(extr[0], np.eye(3, 4), atol=1e-7)  # the first camera is the world frame
    (demo.work_dir / "p.ply").write_bytes(demo.export("points.ply"))
    half = len(read_ply(demo.work_dir / "p.ply"))
    assert 0.4 * FRAMES * 28 * 42 <= half <= 0.6 * FRAMES * 28 * 42
    demo.view.set_conf_percentile(90.0)  # the slider moved: fewer points
    (demo.work_dir / "p.ply").write_bytes(demo.export("points.ply"))
    tenth = len(read_ply(demo.work_dir / "p.ply"))
    assert 0.05 * FRAMES * 28 * 42 <= tenth <= 0.15 * FRAMES * 28 * 42
    scene = trimesh.load(io.BytesIO(demo.export("scene.glb")), file_type="glb")
    clouds = [g for g in scene.geometry.values() if isinstance(g, trimesh.PointCloud)]
    assert len(clouds) == 1 and len(clouds[0].vertices) == tenth
    demo.view.set_conf_percentile(50.0)


@pytest.mark.slow
def test_zip_of_images_replaces_the_reconstruction(demo):
    summary = demo.process("frames.zip", _zip())
    assert summary["frames"] == FRAMES and len(demo.view.frames) == FRAMES
    assert sorted(p.name for p in (demo.run_dir.parent / "input" / "frames").iterdir()) == [
        "000.png",
        "001.png",
        "002.png",
    ]


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("notes.txt", b"not a video", "is not an image or a video"),
        ("big.gif", b"\0" * (2 << 20), "more than the 1 MB accepted"),
        ("bad.zip", b"PK not a zip", "is not a readable zip file"),
        ("empty.zip", None, "holds no image"),
    ],
)
def test_bad_uploads_are_one_line_on_the_page(demo, name, content, message):
    if content is None:
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w") as z:
            z.writestr("a.txt", "x")
        content = buf.getvalue()
    with pytest.raises(demo_cli.DemoError, match=message):
        demo.process(name, content)
    assert message in demo.status.content and "\n" not in demo.status.content


def test_argument_errors(capsys):
    for argv, text in (
        (["--size", "50"], "--size must be a positive multiple of 14, got 50"),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ):
        assert demo_cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("xsv-demo: error: ") and text in err and "\n" not in err


CHROMIUM = pathlib.Path("/usr/bin/chromium")


class _Page:
    """A page of headless Chromium driven through the DevTools protocol (websockets, viser's own
    dependency): evaluate JavaScript, set a file input's files."""

    def __init__(self, ws):
        self.ws, self._ids = ws, iter(range(1, 1 << 30))

    async def call(self, method, **params):
        i = next(self._ids)
        await self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads(await self.ws.recv())
            if msg.get("id") == i:
                assert "error" not in msg, msg
                return msg.get("result", {})

    async def js(self, expression):
        res = await self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return res.get("result", {}).get("value")

    async def wait(self, expression, timeout=120.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = await self.js(expression)
            if value:
                return value
            await asyncio.sleep(0.2)
        raise AssertionError(f"timed out waiting for {expression}")


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.skipif(
    not CHROMIUM.exists() and not in_ci(),
    reason="needs /usr/bin/chromium (apt-get install chromium; CI installs it and fails without it)",
)
def test_upload_and_download_in_chromium(demo, tmp_path):
    """The page in headless Chromium: a GIF given to the upload button streams (the page says
    how many frames came), and each download button saves its file, equal to the demo's export."""
    websockets = pytest.importorskip("websockets")
    clip = tmp_path / "clip.gif"
    clip.write_bytes(_gif())
    downloads = tmp_path / "downloads"
    downloads.mkdir()
    profile = tmp_path / "profile"
    proc = subprocess.Popen(
        [
            str(CHROMIUM),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--use-angle=swiftshader",
            "--remote-debugging-port=0",
            f"--user-data-dir={profile}",
            "--window-size=1280,900",
            "about:blank",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (port_file.exists() and port_file.read_text().strip()):
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        request = urllib.request.Request(f"http://127.0.0.1:{port}/json/new?{demo.url}", method="PUT")
        target = json.loads(urllib.request.urlopen(request, timeout=30).read())
        before = demo._uploads

        async def drive():
            async with websockets.connect(target["webSocketDebuggerUrl"], max_size=None) as ws:
                page = _Page(ws)
                await page.call("Page.enable")
                await page.call("Page.setDownloadBehavior", behavior="allow", downloadPath=str(downloads))
                await page.wait("document.querySelector('input[type=file]') !== null")
                doc = await page.call("DOM.getDocument", depth=-1, pierce=True)
                node = await page.call("DOM.querySelector", nodeId=doc["root"]["nodeId"], selector="input[type=file]")
                await page.call("DOM.setFileInputFiles", files=[str(clip)], nodeId=node["nodeId"])
                # the live view's panel counts the frames as they come; the demo's status says when it is done
                await page.wait(
                    f"document.body.innerText.includes('{FRAMES} frames (last: source frame {FRAMES - 1})')"
                )
                await page.wait("document.body.innerText.includes('clip.gif: 3 frames')")
                for name in demo_cli.DOWNLOADS:
                    clicked = await page.js(
                        f"(() => {{ const b = [...document.querySelectorAll('button')]"
                        f".find(b => b.innerText.includes('download {name}')); "
                        f"if (!b || b.disabled) return false; b.click(); return true; }})()"
                    )
                    assert clicked, name
                    deadline = time.monotonic() + 60
                    while time.monotonic() < deadline and not (downloads / name).exists():
                        await asyncio.sleep(0.2)

        asyncio.run(drive())
    finally:
        proc.kill()
        proc.wait()
    assert demo._uploads == before + 1 and len(demo.view.frames) == FRAMES
    for name in demo_cli.DOWNLOADS:
        assert (downloads / name).read_bytes() == demo.export(name), name
