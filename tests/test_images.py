"""xsv_jax.images: the reference's preprocessing rules, loaders' errors, validate_video."""

from __future__ import annotations

import sys
import warnings

import chex
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from xsv_jax import images as im


def _noise_image(width, height, seed=0, mode="RGB"):
    channels = 4 if mode == "RGBA" else 3
    data = np.random.default_rng(seed).integers(0, 256, size=(height, width, channels))
    return Image.fromarray(data.astype(np.uint8), mode)


def _save(tmp_path, name, width, height, seed=0, mode="RGB"):
    path = tmp_path / name
    _noise_image(width, height, seed, mode).save(path)
    return path


def _pil_resized(path, size):
    """Independent expectation: PIL BICUBIC resize, /255, channels last."""
    img = Image.open(path).convert("RGB").resize(size, Image.Resampling.BICUBIC)
    return np.asarray(img, np.float32) / 255.0


# ----------------------------------------------------------------------------- crop mode


def test_crop_4_3_gives_392x518(tmp_path):
    path = _save(tmp_path, "a.png", 640, 480)
    out = im.load_and_preprocess_images([path])
    chex.assert_shape(out, (1, 392, 518, 3))
    chex.assert_type(out, np.float32)
    np.testing.assert_array_equal(out[0], _pil_resized(path, (518, 392)))
    assert 0.0 <= out.min() and out.max() <= 1.0


def test_crop_portrait_is_centre_cropped(tmp_path):
    path = _save(tmp_path, "p.png", 480, 640)  # -> 518 x round(640*518/480/14)*14 = 686
    out = im.load_and_preprocess_images([str(path)], mode="crop")
    chex.assert_shape(out, (1, 518, 518, 3))
    full = _pil_resized(path, (518, 686))
    start = (686 - 518) // 2
    np.testing.assert_array_equal(out[0], full[start : start + 518])


def test_crop_uses_python_round_half_even(tmp_path):
    # height * (518 / width) / 14 = 2.5 exactly -> Python round gives 2 -> 28 rows
    path = _save(tmp_path, "w.png", 518, 35)
    assert im.load_and_preprocess_images([path]).shape == (1, 28, 518, 3)


def test_custom_target(tmp_path):
    path = _save(tmp_path, "a.png", 640, 480)
    # 480 * (84 / 640) / 14 = 4.5 -> round half to even -> 4 -> 56 rows
    assert im.load_and_preprocess_images([path], target=84).shape == (1, 56, 84, 3)


# ----------------------------------------------------------------------------- pad mode


def test_pad_landscape_and_portrait(tmp_path):
    land = _save(tmp_path, "l.png", 640, 480, seed=1)
    port = _save(tmp_path, "p.png", 480, 640, seed=2)
    out = im.load_and_preprocess_images([land, port], mode="pad")
    chex.assert_shape(out, (2, 518, 518, 3))
    pad = (518 - 392) // 2  # 63 rows/cols on each side
    np.testing.assert_array_equal(out[0, pad : pad + 392], _pil_resized(land, (518, 392)))
    assert np.all(out[0, :pad] == 1.0) and np.all(out[0, pad + 392 :] == 1.0)
    np.testing.assert_array_equal(out[1, :, pad : pad + 392], _pil_resized(port, (392, 518)))
    assert np.all(out[1, :, :pad] == 1.0) and np.all(out[1, :, pad + 392 :] == 1.0)


def test_mixed_shapes_padded_white_with_warning(tmp_path):
    land = _save(tmp_path, "l.png", 640, 480, seed=1)
    port = _save(tmp_path, "p.png", 480, 640, seed=2)
    with pytest.warns(UserWarning, match="different shapes"):
        out = im.load_and_preprocess_images([land, port], mode="crop")
    chex.assert_shape(out, (2, 518, 518, 3))
    pad = (518 - 392) // 2
    assert np.all(out[0, :pad] == 1.0) and np.all(out[0, pad + 392 :] == 1.0)


# ----------------------------------------------------------------------------- colour


def test_rgba_composited_on_white(tmp_path):
    data = np.zeros((48, 64, 4), np.uint8)
    data[..., 0] = 200  # red, fully transparent on the left half, opaque on the right half
    data[:, 32:, 3] = 255
    path = tmp_path / "rgba.png"
    Image.fromarray(data, "RGBA").save(path)
    out = im.load_and_preprocess_images([path], target=56)
    chex.assert_shape(out, (1, 42, 56, 3))
    np.testing.assert_array_equal(out[0, :, :20], 1.0)  # transparent -> white
    red = np.broadcast_to(np.float32([200 / 255, 0, 0]), (42, 20, 3))
    np.testing.assert_allclose(out[0, :, -20:], red, atol=1e-6)


def test_grayscale_converted_to_rgb(tmp_path):
    path = tmp_path / "g.png"
    Image.fromarray(np.full((28, 28), 128, np.uint8), "L").save(path)
    out = im.load_and_preprocess_images([path], target=28)
    chex.assert_shape(out, (1, 28, 28, 3))
    np.testing.assert_allclose(out, 128 / 255, atol=1e-6)


def test_16bit_greyscale_is_scaled_not_saturated(tmp_path):
    # 128 * 257 is 8-bit grey 128 widened to 16 bits; PIL's convert("RGB") clips it to 255
    path = tmp_path / "g16.png"
    Image.fromarray(np.full((28, 28), 128 * 257, np.uint16)).save(path)
    assert Image.open(path).mode.startswith("I")
    np.testing.assert_allclose(im.load_and_preprocess_images([path], target=28), 128 / 255, atol=1e-6)
    np.testing.assert_allclose(im.read_video_frames(path, target=28), 128 / 255, atol=1e-6)


def _grey_alpha(tmp_path):
    """An LA image: grey 40, transparent on the left half, opaque on the right half."""
    data = np.zeros((42, 56, 2), np.uint8)
    data[..., 0] = 40
    data[:, 28:, 1] = 255
    path = tmp_path / "la.png"
    Image.fromarray(data, "LA").save(path)
    return path


def test_grey_alpha_composited_on_white_by_every_loader(tmp_path):
    path = _grey_alpha(tmp_path)
    as_file = im.load_and_preprocess_images([path], target=56)
    np.testing.assert_array_equal(as_file[0, :, :20], 1.0)  # transparent -> white
    np.testing.assert_allclose(as_file[0, :, -20:], 40 / 255, atol=1e-6)
    # as an (animated-capable) single file and as an RGBA array: the same pixels
    np.testing.assert_array_equal(im.read_video_frames(path, target=56), as_file)
    rgba = np.asarray(Image.open(path).convert("RGBA"))
    np.testing.assert_array_equal(im.preprocess_array(rgba, target=56), as_file)


# ----------------------------------------------------------------------------- bounds


def test_decompression_bomb_is_a_one_line_error(tmp_path, monkeypatch):
    path = _save(tmp_path, "big.png", 64, 48)
    gif = tmp_path / "big.gif"
    _noise_image(64, 48).save(gif)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 64 * 48 // 4)  # PIL errors above twice this
    for load in (lambda: im.load_and_preprocess_images([path]), lambda: im.read_video_frames(gif)):
        with pytest.raises(ValueError, match="big") as info:
            load()
        assert "decompression bomb" in str(info.value) and "\n" not in str(info.value)


def test_tall_sliver_is_refused_before_resizing(tmp_path, monkeypatch):
    path = _save(tmp_path, "sliver.png", 1, 2000)  # crop mode: 518 x 1,036,000 before the crop
    sizes = []
    resize = Image.Image.resize

    def recording_resize(self, size, *args, **kwargs):
        sizes.append(size)
        return resize(self, size, *args, **kwargs)

    monkeypatch.setattr(Image.Image, "resize", recording_resize)
    with pytest.raises(ValueError, match=r"sliver.png.*too elongated.*518x1036000"):
        im.load_and_preprocess_images([path])
    assert sizes == []  # nothing was allocated at that size
    # the bound is on the pre-crop size: a 1:16 portrait still loads, centre-cropped
    assert 518 * round(16 * 518 / 14) * 14 <= im.MAX_RESIZED_PIXELS
    out = im.load_and_preprocess_images([_save(tmp_path, "tall.png", 20, 320)])
    chex.assert_shape(out, (1, 518, 518, 3))


def test_frame_cap_on_animated_images(tmp_path):
    frames = [_noise_image(28, 28, seed=i) for i in range(5)]
    path = tmp_path / "clip.gif"
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=40, loop=0)
    with pytest.warns(UserWarning, match="more than 3 frames"):
        assert im.read_video_frames(path, target=28, frame_cap=3).shape[0] == 3
    assert im.read_video_frames(path, target=28, frame_cap=None).shape[0] == 5
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an explicit max_frames truncates silently
        assert im.read_video_frames(path, target=28, frame_cap=2, max_frames=4).shape[0] == 4
    with pytest.raises(ValueError, match="frame_cap"):
        im.read_video_frames(path, frame_cap=0)


def test_default_frame_cap_is_finite():
    import inspect

    default = inspect.signature(im.read_video_frames).parameters["frame_cap"].default
    assert default == im.DEFAULT_FRAME_CAP and 1 <= default <= 10_000


# ----------------------------------------------------------------------------- folders, arrays


def test_folder_is_listed_sorted(tmp_path):
    for i, name in enumerate(["b.png", "a.JPG", "c.jpeg"]):
        _save(tmp_path, name, 56, 42, seed=i)
    (tmp_path / "notes.txt").write_text("not an image")
    files = im.list_image_files(tmp_path)
    assert [p.name for p in files] == ["a.JPG", "b.png", "c.jpeg"]
    out = im.load_and_preprocess_images(tmp_path, target=56)
    chex.assert_shape(out, (3, 42, 56, 3))


def test_preprocess_array_matches_file_path(tmp_path):
    img = _noise_image(640, 480, seed=3)
    path = tmp_path / "a.png"
    img.save(path)
    ref = im.load_and_preprocess_images([path], mode="pad")
    arr = np.asarray(img)
    np.testing.assert_array_equal(im.preprocess_array(arr[None], mode="pad"), ref)
    np.testing.assert_array_equal(im.preprocess_array(arr, mode="pad"), ref)
    as_float = arr.astype(np.float32) / 255
    np.testing.assert_array_equal(im.preprocess_array(as_float, mode="pad"), ref)
    np.testing.assert_array_equal(im.preprocess_array([arr], mode="pad"), ref)


def test_preprocess_array_errors():
    with pytest.raises(ValueError, match="channels last"):
        im.preprocess_array(np.zeros((2, 3, 4, 5, 3)))
    with pytest.raises(ValueError, match="int32"):
        im.preprocess_array(np.zeros((1, 28, 28, 3), np.int32))
    with pytest.raises(ValueError, match="at least 1"):
        im.preprocess_array([])


# ----------------------------------------------------------------------------- errors


def test_missing_path_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.png"):
        im.load_and_preprocess_images([tmp_path / "nope.png"])
    with pytest.raises(FileNotFoundError, match="missing_dir"):
        im.load_and_preprocess_images(tmp_path / "missing_dir")
    with pytest.raises(FileNotFoundError):
        im.list_image_files(tmp_path / "missing_dir")


def test_corrupt_file_is_named(tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"this is not a png")
    with pytest.raises(ValueError, match="broken.png"):
        im.load_and_preprocess_images([bad])
    # a truncated real image fails on load, naming the file too
    good = _save(tmp_path, "trunc.png", 64, 48)
    good.write_bytes(good.read_bytes()[:60])
    with pytest.raises(ValueError, match="trunc.png"):
        im.load_and_preprocess_images([good])


def test_empty_inputs(tmp_path):
    with pytest.raises(ValueError, match="no image files"):
        im.load_and_preprocess_images(tmp_path)
    with pytest.raises(ValueError, match="at least 1"):
        im.load_and_preprocess_images([])


def test_bad_options(tmp_path):
    path = _save(tmp_path, "a.png", 64, 48)
    with pytest.raises(ValueError, match="multiple of 14"):
        im.load_and_preprocess_images([path], target=500)
    with pytest.raises(ValueError, match="mode"):
        im.load_and_preprocess_images([path], mode="stretch")


# ----------------------------------------------------------------------------- video


def test_read_animated_gif(tmp_path):
    frames = [_noise_image(84, 56, seed=i) for i in range(5)]
    path = tmp_path / "clip.gif"
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=40, loop=0)
    out = im.read_video_frames(path, target=84, stride=2)
    chex.assert_shape(out, (3, 56, 84, 3))
    assert im.read_video_frames(path, target=84, max_frames=2).shape[0] == 2


def test_read_video_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.mp4"):
        im.read_video_frames(tmp_path / "absent.mp4")
    with pytest.raises(IsADirectoryError):
        im.read_video_frames(tmp_path)


def test_read_video_without_decoder_says_what_to_install(tmp_path, monkeypatch):
    # neither decoder importable, whatever this environment has installed (None in sys.modules
    # makes an import raise ImportError)
    for name in ("cv2", "imageio", "imageio.v3", "av"):
        monkeypatch.setitem(sys.modules, name, None)
    path = tmp_path / "clip.mp4"
    path.write_bytes(b"\x00" * 16)
    with pytest.raises(ImportError, match="opencv-python"):
        im.read_video_frames(path)


# ----------------------------------------------------------------------------- validate_video


def test_validate_video_layouts():
    info = im.validate_video(np.zeros((4, 28, 42, 3), np.float32))
    assert info == im.VideoInfo(1, 4, 28, 42, False, False)
    assert info.shape == (1, 4, 28, 42, 3)
    info = im.validate_video(jnp.zeros((2, 3, 14, 28, 3), jnp.bfloat16))
    assert (info.batch, info.frames, info.batched) == (2, 3, True)
    info = im.validate_video(np.zeros((2, 14, 14, 3), np.float16), single_frame=True)
    assert info == im.VideoInfo(2, 1, 14, 14, True, True)
    info = im.validate_video(np.zeros((14, 14, 3)), single_frame=True)
    assert info.shape == (1, 1, 14, 14, 3)
    assert im.validate_video(np.zeros((1, 16, 16, 3)), patch_size=8).height == 16


def test_validate_video_errors():
    with pytest.raises(TypeError, match=r"uint8.*\[0, 1\]"):
        im.validate_video(np.zeros((2, 28, 28, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\(2, 3, 28, 28\).*channels-first"):
        im.validate_video(np.zeros((2, 3, 28, 28), np.float32))
    with pytest.raises(ValueError, match=r"multiples of the patch size 14.*H=30"):
        im.validate_video(np.zeros((2, 30, 28, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[S, H, W, 3\] or \[B, S, H, W, 3\].*\(28, 28, 3\)"):
        im.validate_video(np.zeros((28, 28, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[H, W, 3\] or \[B, H, W, 3\]"):
        im.validate_video(np.zeros((1, 2, 28, 28, 3), np.float32), single_frame=True)
    with pytest.raises(TypeError, match="array"):
        im.validate_video([[0.0]])
