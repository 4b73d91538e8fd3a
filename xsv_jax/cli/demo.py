"""``xsv-demo``: a browser demo -- drop images or a video, watch the reconstruction grow, download it.

Usage::

    xsv-demo [--checkpoint PATH | hf:OWNER/NAME] [--config ARCH.json] [--size W] [--max-frames N]
             [--cache-policy {xstream,sliding_window,sink_window,infinite,ovggt}] [--max-tokens T]
             [--host HOST] [--port P] [--points-per-frame N] [--max-upload-mb M] [--work-dir DIR]
             [--seed S] [-q | -v] [--no-compile-cache]

Serves a page (viser, the ``view`` extra; ``http://127.0.0.1:8080`` by default) with the live
3-D view of :mod:`xsv_jax.io.view` and, in its panel:

* an **upload** button: a video (``.mp4``, ``.mov``, ... with the ``video`` extra), an animated
  GIF / WebP / PNG, one image, or a ``.zip`` of images (streamed in file-name order). The file
  is streamed through the model exactly as ``xsv-stream`` streams it (the same store, cameras in
  the first camera's frame, the same exports), and the page shows each frame's points and
  camera as it comes;
* the **confidence percentile** and **frames shown** sliders of the live view;
* **download** buttons for ``scene.glb``, ``points.ply`` and ``trajectory.txt``: the point
  cloud is rebuilt at the slider's percentile, taken per frame as the page shows it.

One upload is streamed at a time; a new one replaces the previous reconstruction. Each upload's
outputs are kept in a folder of ``--work-dir`` (default: a temporary folder removed at exit).
Uploads are bounded: at most ``--max-upload-mb`` (default 512) MB, at most ``--max-frames``
frames (default 500), and a zip's images are read by their base names only (no paths), up to
the same total size.
"""

from __future__ import annotations

import argparse
import io
import pathlib
import shutil
import sys
import tempfile
import threading
import warnings
import zipfile
from typing import Optional

from xsv_jax.cli import (
    ArgumentParser,
    Console,
    add_compile_cache_args,
    add_verbosity_args,
    cache_config,
    enable_compile_cache,
    one_line,
)

__all__ = ["DOWNLOADS", "Demo", "build_parser", "main"]

PROG = "xsv-demo"
DOWNLOADS = ("scene.glb", "points.ply", "trajectory.txt")
DEFAULT_MAX_FRAMES = 500


class DemoError(ValueError):
    """An upload that cannot be streamed (one line, shown on the page)."""


class Demo:
    """The demo's server: a :class:`~xsv_jax.io.view.LiveView` plus upload and download controls.

    Args:
        params, config: the model.
        cache: its :class:`~xsv_jax.CacheConfig`.
        size: the frames' target width (a multiple of 14).
        work_dir: where each upload and its outputs go.
        host, port: where the page is served (port 0: any free port).
        max_frames: frames streamed of an upload, at most.
        max_upload_bytes: the largest upload (and unzipped total) accepted.
        points_per_frame: points per frame sent to the page.
        conf_percentile: the confidence slider's initial value.
        seed: subsampling.
        model_info: the model's description for the runs' summaries (``load_model``'s third item).
    """

    def __init__(
        self,
        params,
        config,
        cache,
        *,
        size: int,
        work_dir,
        host: str = "127.0.0.1",
        port: int = 8080,
        max_frames: int = DEFAULT_MAX_FRAMES,
        max_upload_bytes: int = 512 << 20,
        points_per_frame: int = 2000,
        conf_percentile: float = 50.0,
        seed: int = 0,
        console: Optional[Console] = None,
        model_info: Optional[dict] = None,
    ):
        from xsv_jax.io.view import LiveView

        self.params, self.config, self.cache = params, config, cache
        self.size, self.max_frames, self.max_upload_bytes, self.seed = size, max_frames, max_upload_bytes, seed
        self.work_dir = pathlib.Path(work_dir)
        self.console = console or Console()
        self.model_info = dict(model_info or {"weights": "given", "random": False, "precision": "float32"})
        self.view = LiveView(host, port, points_per_frame=points_per_frame, conf_percentile=conf_percentile, seed=seed)
        self.server = self.view.server
        self.run_dir: Optional[pathlib.Path] = None
        self.summary: Optional[dict] = None
        self._uploads = 0
        self._busy = threading.Lock()
        gui = self.server.gui
        self.upload_button = gui.add_upload_button("upload images (.zip), a video or a GIF", icon="upload")
        self.status = gui.add_markdown("Upload a video, an animated GIF, an image or a .zip of images.")
        self.download_buttons = {name: gui.add_button(f"download {name}", disabled=True) for name in DOWNLOADS}
        self.upload_button.on_upload(self._on_upload)
        for name, button in self.download_buttons.items():
            button.on_click(lambda event, name=name: self._on_download(event, name))

    @property
    def url(self) -> str:
        """The page's address."""
        return self.view.url

    # ------------------------------------------------------------------ uploads

    def _on_upload(self, event) -> None:
        upload = event.target.value
        threading.Thread(target=self.process, args=(upload.name, upload.content), daemon=True).start()

    def process(self, filename: str, content: bytes) -> dict:
        """Streams one upload (its file name and bytes) into the view and its outputs; returns the
        run's summary. Errors are shown on the page in one line (and raised as ``DemoError``)."""
        from xsv_jax.cli import stream as cli

        if not self._busy.acquire(blocking=False):
            self.status.content = "**Busy**: the previous upload is still streaming; try again when it is done."
            raise DemoError("an upload is already streaming")
        try:
            for button in self.download_buttons.values():
                button.disabled = True
            self._uploads += 1
            run = self.work_dir / f"upload_{self._uploads:04d}"
            source = self._unpack(filename, content, run / "input")
            self.view.clear()
            self.status.content = f"Streaming **{pathlib.Path(filename).name}** ..."
            args = cli.build_parser().parse_args(
                [
                    str(source),
                    "--out",
                    str(run / "out"),
                    "--size",
                    str(self.size),
                    "--max-frames",
                    str(self.max_frames),
                    "--export",
                    "ply,glb",
                    "--conf-per-frame",
                    "--conf-percentile",
                    str(self.view.conf_percentile),
                    "--seed",
                    str(self.seed),
                    "--no-progress",
                    "-qq",
                    "--save-state-every",
                    "0",
                    "--view-exit",
                ]
            )
            model = (self.params, self.config, self.model_info)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                summary = cli.run(args, model=lambda: model, view=self.view)
            self.run_dir, self.summary = run / "out", summary
            for button in self.download_buttons.values():
                button.disabled = False
            self.status.content = (
                f"**{pathlib.Path(filename).name}**: {summary['frames']} frames of "
                f"{summary['image_hw'][0]}x{summary['image_hw'][1]}; download below"
            )
            self.console.info(f"{PROG}: streamed {filename}: {summary['frames']} frames")
            return summary
        except (cli.UsageError, DemoError, ValueError, OSError, ImportError) as err:
            message = one_line(err)
            self.status.content = f"**Cannot stream {pathlib.Path(filename).name}**: {message}"
            self.console.result(f"{PROG}: {filename}: {message}")
            raise DemoError(message) from err
        finally:
            self._busy.release()

    def _unpack(self, filename: str, content: bytes, folder: pathlib.Path) -> pathlib.Path:
        """The upload on disk: the file itself, or a folder of a zip's images (base names only)."""
        from xsv_jax.images import IMAGE_EXTENSIONS

        if len(content) > self.max_upload_bytes:
            raise DemoError(
                f"the upload is {len(content) >> 20} MB, more than the {self.max_upload_bytes >> 20} MB "
                f"accepted (--max-upload-mb)"
            )
        name = pathlib.Path(filename).name or "upload"
        folder.mkdir(parents=True, exist_ok=True)
        if not name.lower().endswith(".zip"):
            path = folder / name
            path.write_bytes(content)
            return path
        images = folder / pathlib.Path(name).stem
        images.mkdir()
        total = 0
        try:
            with zipfile.ZipFile(io.BytesIO(content)) as z:
                for info in z.infolist():
                    base = pathlib.PurePosixPath(info.filename.replace("\\", "/")).name
                    if (
                        info.is_dir()
                        or not base
                        or base.startswith(".")
                        or pathlib.Path(base).suffix.lower() not in IMAGE_EXTENSIONS
                    ):
                        continue
                    total += info.file_size
                    if total > self.max_upload_bytes:
                        raise DemoError(f"the zip's images hold more than {self.max_upload_bytes >> 20} MB")
                    with z.open(info) as src, open(images / base, "wb") as dst:
                        shutil.copyfileobj(src, dst, 1 << 20)
        except zipfile.BadZipFile as err:
            raise DemoError(f"{name} is not a readable zip file ({one_line(err)})") from err
        if not any(images.iterdir()):
            raise DemoError(f"{name} holds no image ({', '.join(IMAGE_EXTENSIONS)})")
        return images

    # ------------------------------------------------------------------ downloads

    def export(self, name: str) -> bytes:
        """The bytes of download ``name`` (one of :data:`DOWNLOADS`) of the last upload, the point
        cloud at the confidence slider's percentile (per frame, as the page shows it)."""
        from xsv_jax.cli import stream as cli

        if name not in DOWNLOADS:
            raise DemoError(f"unknown download {name!r} (choose from {', '.join(DOWNLOADS)})")
        if self.run_dir is None:
            raise DemoError("nothing streamed yet: upload a file first")
        if name != "trajectory.txt":
            with self._busy:
                args = argparse.Namespace(
                    conf_percentile=float(self.view.conf_percentile),
                    conf_per_frame=True,
                    mask="",
                    points_from="points",
                    max_points=1_000_000,
                    voxel_size=0.0,
                    seed=self.seed,
                )
                cli.write_outputs(self.run_dir, ("ply", "glb"), args, tuple(self.summary["image_hw"]))
        return (self.run_dir / name).read_bytes()

    def _on_download(self, event, name: str) -> None:
        try:
            content = self.export(name)
        except DemoError as err:
            self.status.content = f"**{err}**"
            return
        event.client.send_file_download(name, content, save_immediately=True)

    def close(self) -> None:
        """Stops the server."""
        self.view.close()


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``xsv-demo``."""
    from xsv_jax.cli.stream import DEFAULT_SIZE_CHECKPOINT, DEFAULT_SIZE_DEMO

    p = ArgumentParser(
        prog=PROG,
        description="A browser demo: upload images or a video, watch the reconstruction "
        "grow, adjust the confidence filter, download GLB / PLY / the trajectory.",
    )
    p.add_argument("--checkpoint", help="as xsv-stream's (default: the shipped model, docs/model_card.md)")
    p.add_argument("--config", help="architecture JSON (as xsv-stream's)")
    p.add_argument("--random-weights", action="store_true", help="a model of random weights (as xsv-stream's)")
    p.add_argument(
        "--size",
        type=int,
        help=f"target width, a multiple of 14 (default {DEFAULT_SIZE_CHECKPOINT} with "
        f"a checkpoint, {DEFAULT_SIZE_DEMO} for the shipped or a random model)",
    )
    p.add_argument(
        "--max-frames",
        type=int,
        default=DEFAULT_MAX_FRAMES,
        help=f"frames streamed of an upload, at most (default {DEFAULT_MAX_FRAMES})",
    )
    from xsv_jax.kvcache.policies import policy_names

    p.add_argument(
        "--cache-policy",
        default="xstream",
        choices=[n for n in policy_names() if n != "unbounded"],
        help="the KV cache policy (as xsv-stream's; the bounded ones: an upload's length is not known)",
    )
    p.add_argument("--max-tokens", type=int, default=2048)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0: any free port)")
    p.add_argument("--points-per-frame", type=int, default=2000, help="points per frame sent to the page")
    p.add_argument("--max-upload-mb", type=int, default=512, help="largest upload accepted, in MB (default 512)")
    p.add_argument("--work-dir", help="where uploads and their outputs go (default: a temporary folder)")
    p.add_argument("--seed", type=int, default=0)
    add_verbosity_args(p)
    add_compile_cache_args(p)
    return p


def main(argv=None) -> int:
    """Entry point of ``xsv-demo``: serves until Ctrl-C (exit code 0; 2 for a bad setting)."""
    from xsv_jax.cli import stream as cli

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    console = Console.from_args(args)
    size = args.size or (cli.DEFAULT_SIZE_CHECKPOINT if args.checkpoint else cli.DEFAULT_SIZE_DEMO)
    problems = [
        (size <= 0 or size % 14, f"--size must be a positive multiple of 14, got {size}"),
        (args.max_frames < 1, f"--max-frames must be >= 1, got {args.max_frames}"),
        (not 0 <= args.port <= 65535, f"--port must be in [0, 65535], got {args.port}"),
        (args.max_upload_mb < 1, f"--max-upload-mb must be >= 1, got {args.max_upload_mb}"),
    ]
    bad = next((message for failed, message in problems if failed), None)
    if bad:
        print(f"{PROG}: error: {bad}", file=sys.stderr)
        return 2
    enable_compile_cache(not args.no_compile_cache)
    work = pathlib.Path(args.work_dir) if args.work_dir else pathlib.Path(tempfile.mkdtemp(prefix="xsv-demo-"))
    try:
        params, config, info = cli.load_model(
            args.checkpoint, args.config, args.seed, random_weights=args.random_weights
        )
        cache = cache_config(args.cache_policy, args.max_tokens)
        demo = Demo(
            params,
            config,
            cache,
            size=size,
            work_dir=work,
            host=args.host,
            port=args.port,
            max_frames=args.max_frames,
            max_upload_bytes=args.max_upload_mb << 20,
            points_per_frame=args.points_per_frame,
            seed=args.seed,
            console=console,
            model_info=info,
        )
    except (cli.UsageError, ValueError, ImportError, OSError) as err:
        print(f"{PROG}: error: {one_line(err)}", file=sys.stderr)
        return 2
    if info["random"]:
        console.result(cli.RANDOM_WARNING.replace("this run shows", "the demo shows"))
    console.result(f"{PROG}: serving {demo.url} (Ctrl-C to quit)")
    try:
        cli.wait_for_interrupt()
    finally:
        demo.close()
        if not args.work_dir:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
