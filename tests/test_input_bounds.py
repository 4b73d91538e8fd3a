"""Small files that decode to gigabytes, and inputs that would block: refused from the header
(before any pixel is decoded) or before they are opened, in one line."""

from __future__ import annotations

import io
import os
import struct
import threading
import zlib

import numpy as np
import pytest
from PIL import Image

from xsv_jax import images
from xsv_jax.cli import stream as cli
from xsv_jax.evaluation.datasets import read_depth_png


def _png(mode: str, width: int, height: int) -> bytes:
    """A PNG whose header says ``width x height`` but whose data holds one pixel: decoding it
    would allocate the whole image; only a check of the header avoids that."""
    buf = io.BytesIO()
    Image.new(mode, (1, 1)).save(buf, "PNG")
    data = bytearray(buf.getvalue())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    return bytes(data)


def _gif(width: int, height: int) -> bytes:
    """A one-pixel GIF frame on a ``width x height`` canvas."""
    buf = io.BytesIO()
    Image.new("P", (1, 1)).save(buf, "GIF")
    data = bytearray(buf.getvalue())
    data[6:10] = struct.pack("<HH", width, height)
    return bytes(data)


@pytest.mark.parametrize(
    "mode,width,height",
    [
        ("I;16", 9000, 9000),  # 81 Mpx of 16-bit grey: 162 MB decoded, 2.6 GB as float64
        ("RGBA", 7200, 7200),  # 51.8 Mpx
        ("RGB", 12000, 6000),  # 72 Mpx
    ],
)
def test_an_image_bomb_is_refused_from_its_header(tmp_path, mode, width, height):
    path = tmp_path / "bomb.png"
    path.write_bytes(_png(mode, width, height))
    assert path.stat().st_size < 1000
    with pytest.raises(
        ValueError,
        match=rf"bomb.png is {width}x{height} .*decoding it would take "
        rf"\d+ MB .*downscale it first",
    ):
        images.load_and_preprocess_images([path], target=518)


def test_a_camera_photo_is_within_the_bounds(tmp_path):
    with Image.open(io.BytesIO(_png("RGB", 8000, 6000))) as img:  # 48 Mpx, header only
        images.check_decode_size(img, "photo.png")


def test_an_animation_on_a_huge_canvas_is_refused(tmp_path):
    path = tmp_path / "canvas.gif"
    path.write_bytes(_gif(9000, 9000))
    with pytest.raises(ValueError, match="canvas.gif is 9000x9000 .*decoding it would take 324 MB"):
        list(images.iter_video_frames(path, "crop", 518))


def test_an_evaluation_depth_png_bomb_is_refused(tmp_path):
    path = tmp_path / "depth.png"
    path.write_bytes(_png("I;16", 9000, 9000))
    with pytest.raises(ValueError, match="decoding it would take"):
        read_depth_png(path, 5000.0)


def test_the_stream_cli_refuses_a_bomb_in_one_line(tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "000.png").write_bytes(_png("I;16", 9000, 9000))
    assert cli.main([str(folder), "--out", str(tmp_path / "o"), "--size", "84"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no frame could be read" in err and "downscale" in err


def test_sixteen_bit_grey_scales_as_before():
    values = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    got = np.asarray(images._to_rgb(Image.fromarray(values)))[..., 0]  # mode I;16
    np.testing.assert_array_equal(got, np.round(values / 257.0).astype(np.uint8))


def _with_fifo(path, body):
    """Runs ``body`` with a FIFO at ``path``; a writer unblocks a reader that opened it."""
    os.mkfifo(path)
    done = threading.Event()

    def unblock():
        if not done.wait(10):
            with open(path, "wb"):
                pass

    t = threading.Thread(target=unblock, daemon=True)
    t.start()
    try:
        return body()
    finally:
        done.set()
        t.join(15)


def test_a_fifo_as_an_image_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "frame.png"

    def body():
        with pytest.raises(ValueError, match="not a regular file"):
            images.load_and_preprocess_images([fifo])
        with pytest.raises(ValueError, match="not a regular file"):
            list(images.iter_video_frames(fifo.with_name("frame.png")))

    _with_fifo(fifo, body)


def test_a_fifo_as_input_list_is_refused_without_blocking(tmp_path, capsys):
    fifo = tmp_path / "list.txt"

    def body():
        return cli.main(["--input-list", str(fifo), "--out", str(tmp_path / "o")])

    assert _with_fifo(fifo, body) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a regular file" in err


def test_a_video_too_large_to_decode_is_refused_from_its_header(tmp_path, monkeypatch):
    cv2 = pytest.importorskip("cv2")
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (32, 24))
    if not writer.isOpened():
        pytest.skip("OpenCV cannot write MJPG here")
    for _ in range(2):
        writer.write(np.zeros((24, 32, 3), np.uint8))
    writer.release()
    assert len(list(images.iter_video_frames(path, "crop", 28))) == 2
    monkeypatch.setattr(images, "MAX_DECODED_PIXELS", 32 * 24 - 1)  # as a huge video would be
    with pytest.raises(ValueError, match=r"clip.avi is 32x24 RGB: decoding it would take"):
        list(images.iter_video_frames(path, "crop", 28))


def test_a_video_read_with_imageio_is_refused_from_its_header(tmp_path, monkeypatch):
    iio = pytest.importorskip("imageio.v3")
    pytest.importorskip("av")
    path = tmp_path / "clip.avi"
    iio.imwrite(path, np.zeros((2, 24, 32, 3), np.uint8), plugin="pyav", codec="mpeg4", fps=5)
    monkeypatch.setattr(images, "_video_backend", lambda p: images._video_frames_imageio)  # not OpenCV
    assert len(list(images.iter_video_frames(path, "crop", 28))) == 2
    decoded = []
    monkeypatch.setattr(images.Image, "fromarray", lambda *a, **k: decoded.append(a) or Image.new("RGB", (1, 1)))
    monkeypatch.setattr(images, "MAX_DECODED_PIXELS", 32 * 24 - 1)  # as a huge video would be
    with pytest.raises(ValueError, match=r"clip.avi is 32x24 RGB: decoding it would take"):
        list(images.iter_video_frames(path, "crop", 28))
    assert decoded == []  # refused before the first frame
    monkeypatch.setattr(images, "MAX_DECODED_PIXELS", 10**9)
    monkeypatch.setattr(images, "MAX_DECODED_BYTES", 32 * 24 * 3 - 1)  # 3 bytes a pixel, counted
    with pytest.raises(ValueError, match=r"clip.avi is 32x24 RGB: decoding it would take"):
        list(images.iter_video_frames(path, "crop", 28))
