"""The live view of ``make stream``'s run as a PNG (``docs/model_card_view.png``).

Streams the built-in scene through the shipped model as ``make stream`` does (``xsv-stream``'s
defaults), feeding a :class:`xsv_jax.io.view.LiveView` on a free local port, then renders the
page in headless Chromium (software WebGL) and writes the screenshot.

    python tools/view_screenshot.py [--out docs/model_card_view.png] [--frames 8] [--size 800 600]
    python tools/view_screenshot.py --random-weights --out docs/model_card_view_random.png

Needs the view extra (viser) and ``/usr/bin/chromium`` (``apt-get install chromium``).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import signal
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
CHROMIUM = pathlib.Path("/usr/bin/chromium")


def screenshot(url: str, png: pathlib.Path, profile: pathlib.Path, size: tuple[int, int] = (800, 600)) -> pathlib.Path:
    """The page at ``url`` rendered by headless Chromium (software WebGL) as ``png``; Chromium's
    own profile in ``profile``. Raises RuntimeError (with Chromium's last output) if no image came."""
    cmd = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        f"--window-size={size[0]},{size[1]}",
        "--virtual-time-budget=20000",
        f"--screenshot={png}",
        url,
    ]
    for attempt in range(2):  # headless Chromium has been seen to hang, rarely, on a loaded machine
        proc = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
        )
        try:
            _, err = proc.communicate(timeout=60)
            break
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the browser and its renderer / GPU processes
            proc.communicate()
            if attempt:
                raise
    if proc.returncode != 0 or not pathlib.Path(png).is_file():
        raise RuntimeError(f"chromium made no screenshot (exit {proc.returncode}): {err[-2000:]}")
    return pathlib.Path(png)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "model_card_view.png"))
    p.add_argument("--frames", type=int, help="frames of the built-in scene (default: make stream's)")
    p.add_argument("--size", type=int, nargs=2, default=(800, 600), metavar=("W", "H"))
    p.add_argument("--random-weights", action="store_true", help="random weights of the same architecture")
    args = p.parse_args()
    if not CHROMIUM.exists():
        print(f"view_screenshot: needs {CHROMIUM} (apt-get install chromium)", file=sys.stderr)
        return 1
    from xsv_jax.cli import stream as cli
    from xsv_jax.io.view import LiveView

    view = LiveView(port=0)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            argv = ["--out", f"{tmp}/out", "--no-progress", "-q", "--view-exit"]
            if args.random_weights:
                argv += [
                    "--random-weights",
                    "--config",
                    str(ROOT / "xsv_jax" / "weights" / "procedural_small" / "config.json"),
                ]
            if args.frames:
                argv += ["--max-frames", str(args.frames)]
            summary = cli.run(cli.build_parser().parse_args(argv), view=view)
            screenshot(view.url, pathlib.Path(args.out).resolve(), pathlib.Path(tmp) / "profile", tuple(args.size))
    finally:
        view.close()
    print(f"{summary['frames']} frames of the built-in scene, {summary['model']['weights']}: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
