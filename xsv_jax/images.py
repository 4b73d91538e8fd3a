"""Image loading, preprocessing and input validation (NumPy + PIL, channels-last).

``load_and_preprocess_images`` follows the reference's ``load_and_preprocess_images``
(StreamVGGT ``utils/load_fn.py``) rule for rule, using PIL for the resize so results are
bit-identical, but returns a NumPy array ``[S, H, W, 3]`` float32 in [0, 1] instead of a
channels-first tensor:

* PIL open; an ``RGBA`` image is alpha-composited onto white; then ``convert("RGB")``.
  Two deliberate differences, both for images the reference mishandles: *every* image with
  transparency (``LA``, ``PA``, ``P`` with a transparent colour, ...) is composited onto white,
  not only ``RGBA`` (the reference drops the alpha of a greyscale+alpha image); and 16-bit
  greyscale (``I;16``, ``I``) is scaled to 8 bits (``round(v / 257)``) where the reference's
  ``convert("RGB")`` clips it to 255, i.e. white. Every loader below uses this one rule.
* ``"crop"``: width -> ``target``, height -> ``round(h * (target / w) / 14) * 14``
  (Python round, half to even), PIL BICUBIC, ``/ 255``, and the height is centre-cropped to
  ``target`` (start ``(h' - target) // 2``) when larger.
* ``"pad"``: the long side -> ``target``, the short side rounded the same way, then padded
  with 1.0 to ``target x target`` (top/left get ``pad // 2``).
* Frames of different final shapes are padded with 1.0 (centred) to the largest H and W,
  with a warning.

A 4:3 image gives 392 x 518 (H x W) in crop mode.

Inputs are bounded: an image (or an animation's canvas) of more than ``MAX_DECODED_PIXELS``
pixels, or whose decoded pixels x channels x bytes would exceed ``MAX_DECODED_BYTES``, is
refused from its header, before anything is decoded (:func:`check_decode_size`); PIL's
decompression-bomb limit (``PIL.Image.MAX_IMAGE_PIXELS``) becomes a
ValueError naming the file, an image whose resized (pre-crop) size would exceed
``MAX_RESIZED_PIXELS`` is refused, and ``read_video_frames`` stops at ``DEFAULT_FRAME_CAP``
frames unless told otherwise.
"""

from __future__ import annotations

import os
import pathlib
import warnings
from typing import Iterable, NamedTuple, Sequence, Union

import numpy as np
from PIL import Image, ImageSequence, UnidentifiedImageError

__all__ = [
    "DEFAULT_FRAME_CAP",
    "IMAGE_EXTENSIONS",
    "MAX_DECODED_BYTES",
    "MAX_DECODED_PIXELS",
    "MAX_RESIZED_PIXELS",
    "check_decode_size",
    "VIDEO_EXTENSIONS",
    "VideoInfo",
    "list_image_files",
    "load_and_preprocess_images",
    "preprocess_array",
    "iter_video_frames",
    "read_video_frames",
    "validate_video",
]

PathLike = Union[str, os.PathLike]

#: Extensions (lower case) that ``list_image_files`` picks up.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Extensions ``read_video_frames`` treats as video containers (need OpenCV or imageio).
VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")
#: Animated formats PIL decodes itself, frame by frame.
_PIL_ANIMATED_EXTENSIONS = (".gif", ".webp", ".png", ".apng", ".tif", ".tiff")

#: Most pixels an image may have after the resize and before the centre crop. A tall sliver
#: (e.g. 1 x 2000) in crop mode would otherwise be resized to 518 x 1,036,000 (GBs) only to
#: keep its middle 518 rows; this allows 16 full 518 x 518 frames' worth (~17 MB as uint8).
MAX_RESIZED_PIXELS = 16 * 518 * 518
#: Most pixels an input image, or an animation's canvas, may have; read from its header before
#: it is decoded. The working size is at most 518 wide, so this is ~190 times what a frame
#: needs, and keeps every camera photo (48 Mpx) while refusing a small file that decodes to
#: gigabytes.
MAX_DECODED_PIXELS = 50_000_000
#: Most bytes an input's decoded pixels may take: pixels x channels x bytes per channel (a
#: 50 Mpx RGBA image; 16-bit channels count 2 bytes, 32-bit ones 4).
MAX_DECODED_BYTES = 200_000_000
#: Frames ``read_video_frames`` keeps at most unless ``max_frames`` or ``frame_cap`` say otherwise
#: (a small animated file can decode to any number of full-size frames).
DEFAULT_FRAME_CAP = 500

_MULTIPLE = 14  # the reference rounds sizes to multiples of 14 (the patch size)
_READ_ERRORS = (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError, MemoryError)
_MODES = ("crop", "pad")


# ----------------------------------------------------------------------------- files


def list_image_files(folder: PathLike) -> list[pathlib.Path]:
    """Image files directly inside ``folder``, sorted by file name.

    Args:
        folder: a directory.

    Returns:
        Paths whose extension (case-insensitive) is in ``IMAGE_EXTENSIONS``, sorted by name.

    Raises:
        FileNotFoundError: ``folder`` does not exist.
        NotADirectoryError: ``folder`` is not a directory.
        ValueError: it holds no image files.
    """
    folder = pathlib.Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"image folder not found: {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"not a directory: {folder}")
    files = sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
        key=lambda p: p.name,
    )
    if not files:
        raise ValueError(f"no image files found in {folder} (looked for {', '.join(IMAGE_EXTENSIONS)})")
    return files


def _check_options(mode: str, target: int) -> None:
    """Raise ValueError for an unknown mode or a target that is not a positive multiple of 14."""
    if mode not in _MODES:
        raise ValueError(f"mode must be 'crop' or 'pad', got {mode!r}")
    if isinstance(target, bool) or not isinstance(target, (int, np.integer)):
        raise ValueError(f"target must be an int multiple of {_MULTIPLE}, got {target!r}")
    if target <= 0 or target % _MULTIPLE:
        raise ValueError(
            f"target must be a positive multiple of {_MULTIPLE} (the patch size), got {target}; e.g. 518 = 37 * 14"
        )


_WIDE_MODES = {"I;16": 2, "I;16L": 2, "I;16B": 2, "I;16N": 2, "I": 4, "F": 4}


class _Header(NamedTuple):
    """What :func:`check_decode_size` reads of an image: its size and mode."""

    size: tuple[int, int]
    mode: str

    def getbands(self) -> tuple[str, ...]:
        return ("?",) * Image.getmodebands(self.mode)


def check_decode_size(img: Image.Image, name, channels: int | None = None, itemsize: int | None = None) -> None:
    """Raise ValueError (one line) unless the opened, not yet decoded ``img`` fits
    ``MAX_DECODED_PIXELS`` and ``MAX_DECODED_BYTES``.

    ``channels`` overrides the mode's (an animation's later frames may be decoded as RGBA),
    ``itemsize`` the bytes a channel takes (a decoder's array dtype).
    """
    width, height = img.size
    pixels = width * height
    bands = channels if channels is not None else len(img.getbands())
    nbytes = pixels * bands * (itemsize if itemsize is not None else _WIDE_MODES.get(img.mode, 1))
    if pixels > MAX_DECODED_PIXELS or nbytes > MAX_DECODED_BYTES:
        raise ValueError(
            f"{name} is {width}x{height} {img.mode}: decoding it would take {nbytes / 1e6:.0f} MB "
            f"for {pixels / 1e6:.1f} Mpx, more than an input may ({MAX_DECODED_PIXELS / 1e6:.0f} Mpx, "
            f"{MAX_DECODED_BYTES / 1e6:.0f} MB; frames are worked at most 518 wide): downscale it first"
        )


def _check_regular(path: pathlib.Path) -> None:
    """Refuse a FIFO, socket or device before opening it (a FIFO would block the open)."""
    import stat

    try:
        mode = path.stat().st_mode
    except OSError:
        return  # the open reports it
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        raise ValueError(f"cannot read image file {path}: not a regular file (a FIFO, socket or device)")


def _open_rgb(path: pathlib.Path) -> Image.Image:
    """Open an image file as a fully loaded PIL RGB image (RGBA composited on white)."""
    if not path.exists():
        raise FileNotFoundError(f"image file not found: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"expected an image file, got a directory: {path}")
    _check_regular(path)
    try:
        with Image.open(path) as img:
            check_decode_size(img, path)
            img.load()
            return _to_rgb(img)
    except _READ_ERRORS as err:
        raise ValueError(f"cannot read image file {path}: {_first_line(err)}") from err


def _first_line(err: BaseException) -> str:
    """The first line of an exception's message (PIL's can span lines)."""
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


# ----------------------------------------------------------------------------- core rules


_SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")
_ALPHA_MODES = ("RGBA", "RGBa", "LA", "La", "PA")


def _to_rgb(img: Image.Image) -> Image.Image:
    """The colour rule: 16-bit grey -> 8 bits, transparency composited on white, then RGB."""
    if img.mode in _SIXTEEN_BIT_MODES:
        # PIL's own conversion clips 16-bit values to 255; scale instead (65535 -> 255, and
        # an 8-bit image widened by 257 comes back exactly). (v + 128) // 257 is round(v / 257)
        # for every integer v (no ties), in 4 bytes a pixel rather than float64's 8.
        grey = np.clip(np.asarray(img), 0, 65535).astype(np.uint32)
        grey += 128
        grey //= 257
        img = Image.fromarray(grey.astype(np.uint8), "L")
    if img.mode in _ALPHA_MODES or "transparency" in img.info:
        background = Image.new("RGBA", img.size, (255, 255, 255, 255))
        img = Image.alpha_composite(background, img.convert("RGBA"))
    return img.convert("RGB")


def _target_size(width: int, height: int, mode: str, target: int) -> tuple[int, int]:
    """New (width, height) before cropping/padding, with the reference's arithmetic."""
    if mode == "pad" and width < height:
        new_height = target
        new_width = round(width * (new_height / height) / _MULTIPLE) * _MULTIPLE
    else:  # crop mode, or pad mode with a landscape/square image
        new_width = target
        new_height = round(height * (new_width / width) / _MULTIPLE) * _MULTIPLE
    return new_width, new_height


def _pad_to(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """Pad [h, w, 3] with 1.0 to [height, width, 3], top/left getting ``pad // 2``."""
    h_pad = height - img.shape[0]
    w_pad = width - img.shape[1]
    if h_pad <= 0 and w_pad <= 0:
        return img
    top, left = h_pad // 2, w_pad // 2
    return np.pad(
        img,
        ((top, h_pad - top), (left, w_pad - left), (0, 0)),
        mode="constant",
        constant_values=1.0,
    )


def _preprocess_pil(img: Image.Image, mode: str, target: int, name: str) -> np.ndarray:
    """One RGB PIL image -> [h, w, 3] float32 in [0, 1] (resize, /255, crop or pad)."""
    width, height = img.size
    new_width, new_height = _target_size(width, height, mode, target)
    if new_width <= 0 or new_height <= 0 or new_width * new_height > MAX_RESIZED_PIXELS:
        raise ValueError(
            f"{name}: size {width}x{height} (WxH) is too elongated for {mode} mode; it would be "
            f"resized to {new_width}x{new_height} (at most {MAX_RESIZED_PIXELS} pixels allowed)"
        )
    arr = np.asarray(img.resize((new_width, new_height), Image.Resampling.BICUBIC))
    if mode == "crop" and new_height > target:
        start = (new_height - target) // 2
        arr = arr[start : start + target]
    arr = arr.astype(np.float32) / np.float32(255.0)
    if mode == "pad":
        arr = _pad_to(arr, target, target)
    return arr


def _stack(frames: list[np.ndarray]) -> np.ndarray:
    """Stack [h, w, 3] frames to [S, H, W, 3], padding with 1.0 to the largest H and W."""
    shapes = {f.shape[:2] for f in frames}
    if len(shapes) > 1:
        warnings.warn(
            f"images have different shapes {sorted(shapes)}; padding with 1.0 to the largest height and width",
            stacklevel=3,
        )
        height = max(s[0] for s in shapes)
        width = max(s[1] for s in shapes)
        frames = [_pad_to(f, height, width) for f in frames]
    return np.ascontiguousarray(np.stack(frames, axis=0), dtype=np.float32)


# ----------------------------------------------------------------------------- public loaders


def load_and_preprocess_images(
    paths: Union[PathLike, Sequence[PathLike]], mode: str = "crop", target: int = 518
) -> np.ndarray:
    """Load image files and preprocess them exactly like the reference.

    Args:
        paths: a list of image files, or a folder (its ``list_image_files``).
        mode: ``"crop"`` (width -> target, centre-crop the height) or ``"pad"`` (long side ->
            target, pad to a square with 1.0).
        target: output width (crop) or side (pad); a positive multiple of 14 (default 518).

    Returns:
        [S, H, W, 3] float32 in [0, 1], channels last. H and W are multiples of 14.

    Raises:
        FileNotFoundError: a path does not exist.
        ValueError: empty list or folder, unreadable/corrupt image (the file is named),
            bad ``mode`` or ``target``.
    """
    _check_options(mode, target)
    if isinstance(paths, (str, os.PathLike)):
        path = pathlib.Path(paths)
        if not path.exists():
            raise FileNotFoundError(f"path not found: {path}")
        paths = list_image_files(path) if path.is_dir() else [path]
    paths = [pathlib.Path(p) for p in paths]
    if not paths:
        raise ValueError("at least 1 image path is required")
    frames = [_preprocess_pil(_open_rgb(p), mode, target, str(p)) for p in paths]
    return _stack(frames)


def _array_to_pil(frame: np.ndarray, index: int) -> Image.Image:
    """One [H, W, 3|4] uint8 or float-in-[0,1] frame -> PIL RGB image (RGBA on white)."""
    if frame.ndim != 3 or frame.shape[-1] not in (3, 4):
        raise ValueError(f"frame {index}: expected [H, W, 3] or [H, W, 4], got {frame.shape}")
    if frame.dtype == np.uint8:
        data = frame
    elif np.issubdtype(frame.dtype, np.floating):
        data = np.round(np.clip(frame, 0.0, 1.0) * 255.0).astype(np.uint8)
    else:
        raise ValueError(f"frame {index}: dtype {frame.dtype} not supported; use uint8 in [0, 255] or floats in [0, 1]")
    return _to_rgb(Image.fromarray(np.ascontiguousarray(data)))  # RGB or RGBA from the shape


def preprocess_array(
    images: Union[np.ndarray, Sequence[np.ndarray]], mode: str = "crop", target: int = 518
) -> np.ndarray:
    """Preprocess in-memory frames with the same rules as ``load_and_preprocess_images``.

    Float frames are first quantised to uint8 (``round(clip(x, 0, 1) * 255)``) so that the
    PIL resize is the same as for image files; uint8 frames match the file path exactly.

    Args:
        images: [S, H, W, 3|4] or [H, W, 3|4] array (uint8, or float in [0, 1]), or a
            sequence of [H, W, 3|4] arrays of possibly different sizes. 4 channels = RGBA,
            composited onto white.
        mode: ``"crop"`` or ``"pad"``.
        target: positive multiple of 14 (default 518).

    Returns:
        [S, H', W', 3] float32 in [0, 1].
    """
    _check_options(mode, target)
    if isinstance(images, np.ndarray) or hasattr(images, "shape"):
        arr = np.asarray(images)
        if arr.ndim == 3:
            arr = arr[None]
        if arr.ndim != 4:
            raise ValueError(f"images must be [S, H, W, 3] or [H, W, 3] (channels last), got shape {arr.shape}")
        frames = list(arr)
    else:
        frames = [np.asarray(f) for f in images]
    if not frames:
        raise ValueError("at least 1 image is required")
    out = [_preprocess_pil(_array_to_pil(f, i), mode, target, f"frame {i}") for i, f in enumerate(frames)]
    return _stack(out)


# ----------------------------------------------------------------------------- video


def _video_frames_cv2(path: pathlib.Path) -> Iterable[Image.Image]:
    """Decode a video with OpenCV, yielding PIL RGB frames."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"cannot open video file {path} with OpenCV")
    try:
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        # from the container's header, before a frame is decoded (3 bytes a pixel, BGR)
        check_decode_size(_Header((width, height), "RGB"), path)
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            yield Image.fromarray(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()


def _video_frames_imageio(path: pathlib.Path) -> Iterable[Image.Image]:
    """Decode a video with imageio v3 (needs a backend such as pyav), yielding PIL frames."""
    import imageio.v3 as iio

    with iio.imopen(path, "r", legacy_mode=False) as video:
        # a frame's shape and dtype from the container's header, before any pixel is decoded
        # (pyav's properties read the stream's codec context only)
        props = video.properties(index=0)
        shape = tuple(int(n) for n in props.shape)
        if len(shape) not in (2, 3):
            raise ValueError(f"cannot read video file {path}: its frames are {shape} arrays, not images")
        channels = shape[2] if len(shape) == 3 else 1
        mode = {1: "L", 3: "RGB", 4: "RGBA"}.get(channels, f"{channels}-channel")
        check_decode_size(
            _Header((shape[1], shape[0]), mode), path, channels=channels, itemsize=np.dtype(props.dtype).itemsize
        )
        for frame in video.iter():
            yield Image.fromarray(np.asarray(frame)[..., :3])


def _video_frames_pil(path: pathlib.Path) -> Iterable[Image.Image]:
    """Decode an animated image (GIF, animated WebP/PNG/TIFF) with PIL, yielding RGB frames."""
    _check_regular(path)
    try:
        with Image.open(path) as img:
            # later frames may be decoded as RGBA on the whole canvas
            check_decode_size(img, path, channels=max(4, len(img.getbands())))
            for frame in ImageSequence.Iterator(img):
                yield _to_rgb(frame)
    except _READ_ERRORS as err:
        raise ValueError(f"cannot read frames of {path}: {_first_line(err)}") from err


def _video_backend(path: pathlib.Path):
    """Pick a frame iterator for ``path``; raise ImportError naming what to install."""
    if path.suffix.lower() in _PIL_ANIMATED_EXTENSIONS:
        return _video_frames_pil
    try:
        import cv2  # noqa: F401

        return _video_frames_cv2
    except ImportError:
        pass
    try:
        import imageio.v3  # noqa: F401

        return _video_frames_imageio
    except ImportError:
        pass
    raise ImportError(
        f"reading the video {path.name} needs a video decoder, and none is installed: "
        f"install OpenCV (`pip install opencv-python-headless`) or imageio with PyAV "
        f"(`pip install imageio av`). Alternatively extract the frames to image files "
        f"(e.g. `ffmpeg -i {path.name} frames/%05d.png`) and call load_and_preprocess_images "
        f"on the folder; animated GIF/WebP/PNG files are read with PIL."
    )


def _video_path(path) -> pathlib.Path:
    """``path`` as a Path, with one-line errors for a missing file or a folder."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"video file not found: {path}")
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a directory; use load_and_preprocess_images for a folder of frames")
    _check_regular(path)
    return path


def iter_video_frames(
    path: PathLike, mode: str = "crop", target: int = 518, start: int = 0, stride: int = 1
) -> Iterable[tuple[int, np.ndarray]]:
    """Decode and preprocess a video file lazily, one frame at a time.

    Uses the decoder ``read_video_frames`` picks and the same preprocessing, so frame ``i``
    equals ``read_video_frames(...)[i]`` (for frames of the same shape), but nothing is held.

    Args:
        path: the video file (or animated image).
        mode, target: as in ``load_and_preprocess_images``.
        start: index of the first decoded frame to keep (>= 0).
        stride: then every ``stride``-th frame (>= 1).

    Yields:
        ``(index, frame)``: the frame's index in the file and [H, W, 3] float32 in [0, 1].

    Raises:
        FileNotFoundError, IsADirectoryError, ImportError: as ``read_video_frames``, before the
            first frame.
        ValueError: a frame cannot be decoded (the message names its index); the frames
            before it have been yielded.
    """
    _check_options(mode, target)
    if stride < 1 or start < 0:
        raise ValueError(f"stride must be >= 1 and start >= 0, got stride={stride}, start={start}")
    path = _video_path(path)
    frames = iter(_video_backend(path)(path))
    index = 0
    while True:
        try:
            frame = next(frames)
        except StopIteration:
            return
        except ImportError:
            raise
        except Exception as err:
            raise ValueError(f"{path.name}: cannot decode frame {index}: {_first_line(err)}") from err
        if index >= start and (index - start) % stride == 0:
            yield index, _preprocess_pil(frame, mode, target, f"{path.name} frame {index}")
        index += 1


def read_video_frames(
    path: PathLike,
    mode: str = "crop",
    target: int = 518,
    stride: int = 1,
    max_frames: int | None = None,
    frame_cap: int | None = DEFAULT_FRAME_CAP,
) -> np.ndarray:
    """Read a video file's frames and preprocess them like ``load_and_preprocess_images``.

    Animated GIF / WebP / PNG / TIFF files are decoded with PIL. Other containers (mp4, mov,
    avi, ...) need OpenCV or imageio+PyAV; if neither is installed an ImportError says what
    to install.

    Args:
        path: the video file.
        mode: ``"crop"`` or ``"pad"``.
        target: positive multiple of 14 (default 518).
        stride: keep every ``stride``-th frame (>= 1).
        max_frames: stop after this many kept frames, silently (None: up to ``frame_cap``).
        frame_cap: without ``max_frames``, stop after this many kept frames with a warning
            (default ``DEFAULT_FRAME_CAP``; None lifts the cap).

    Returns:
        [S, H, W, 3] float32 in [0, 1].
    """
    _check_options(mode, target)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    for arg, value in (("max_frames", max_frames), ("frame_cap", frame_cap)):
        if value is not None and value < 1:
            raise ValueError(f"{arg} must be >= 1 or None, got {value}")
    limit = max_frames if max_frames is not None else frame_cap
    path = _video_path(path)
    frames = []
    for index, frame in enumerate(_video_backend(path)(path)):
        if index % stride:
            continue
        if limit is not None and len(frames) >= limit:  # only the cap gets here: a frame beyond it
            warnings.warn(
                f"{path.name} has more than {limit} frames; keeping the first {limit} (frame_cap=None reads them all)",
                stacklevel=2,
            )
            break
        frames.append(_preprocess_pil(frame, mode, target, f"{path.name} frame {index}"))
        if max_frames is not None and len(frames) >= max_frames:
            break
    if not frames:
        raise ValueError(f"no frames could be decoded from {path}")
    return _stack(frames)


# ----------------------------------------------------------------------------- validation


class VideoInfo(NamedTuple):
    """Normalised layout of a validated video array.

    Attributes:
        batch: B (1 when the input had no batch axis).
        frames: S (1 for single-frame input).
        height, width: H and W in pixels.
        batched: the input had an explicit batch axis.
        single_frame: the input was validated as single-frame (``[B, H, W, 3]`` / ``[H, W, 3]``).
    """

    batch: int
    frames: int
    height: int
    width: int
    batched: bool
    single_frame: bool

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        """The normalised shape (B, S, H, W, 3) to reshape the input to."""
        return (self.batch, self.frames, self.height, self.width, 3)


def _is_float_dtype(dtype) -> bool:
    """True for numpy/jax floating dtypes (float16/32/64 and ml_dtypes bfloat16 etc.)."""
    try:
        import jax.numpy as jnp

        return bool(jnp.issubdtype(dtype, jnp.floating))
    except ImportError:  # pragma: no cover - jax is a dependency of the package
        return np.issubdtype(dtype, np.floating)


def validate_video(video, patch_size: int = 14, single_frame: bool = False, name: str = "video") -> VideoInfo:
    """Check that ``video`` is a float, channels-last RGB array the model can take.

    Accepted layouts:

    * ``single_frame=False`` (default): ``[S, H, W, 3]`` (one sequence) or ``[B, S, H, W, 3]``.
    * ``single_frame=True``: ``[H, W, 3]`` (one frame) or ``[B, H, W, 3]`` (one frame for each
      of B sequences, as in streaming).

    Only shape and dtype are inspected (nothing is copied), so jax arrays and tracers are fine.

    Args:
        video: the array (NumPy or jax).
        patch_size: H and W must be multiples of it (default 14).
        single_frame: interpret the input as one frame, see above.
        name: how to call the argument in error messages.

    Returns:
        VideoInfo with B, S, H, W; ``info.shape`` is the normalised (B, S, H, W, 3).

    Raises:
        TypeError: not an array, or not a floating dtype (integer images must be scaled to
            [0, 1] floats first).
        ValueError: wrong rank, channels not last / not 3, or H, W not multiples of
            ``patch_size``.
    """
    if not hasattr(video, "shape") or not hasattr(video, "dtype"):
        raise TypeError(f"{name} must be an array, got {type(video).__name__}")
    shape = tuple(int(d) for d in video.shape)
    dtype = video.dtype
    expected = "[H, W, 3] or [B, H, W, 3]" if single_frame else "[S, H, W, 3] or [B, S, H, W, 3]"
    ranks = (3, 4) if single_frame else (4, 5)
    if len(shape) not in ranks:
        hint = ""
        if not single_frame and len(shape) == 3:
            hint = " (a single frame [H, W, 3] needs a frame axis: video[None])"
        raise ValueError(f"{name} must be {expected}, got shape {shape}{hint}")
    if shape[-1] != 3:
        hint = ""
        if shape[-3] == 3:
            hint = " It looks channels-first; move the channel axis last (e.g. np.moveaxis(x, -3, -1))."
        elif shape[-1] in (1, 4):
            hint = " Convert grayscale/RGBA images to RGB first."
        raise ValueError(f"{name} must be channels-last RGB {expected} with 3 channels, got shape {shape}.{hint}")
    if not _is_float_dtype(dtype):
        raise TypeError(
            f"{name} has dtype {dtype}; expected floating-point RGB in [0, 1]. "
            f"Scale integer images first, e.g. video.astype(np.float32) / 255."
        )
    height, width = shape[-3], shape[-2]
    if min(shape) == 0:
        raise ValueError(f"{name} has an empty dimension: shape {shape}")
    if height % patch_size or width % patch_size:
        raise ValueError(
            f"{name} height and width must be multiples of the patch size {patch_size}; "
            f"got H={height}, W={width} (shape {shape}). Resize with preprocess_array / "
            f"load_and_preprocess_images, or crop to "
            f"{height // patch_size * patch_size}x{width // patch_size * patch_size}."
        )
    if single_frame:
        batched = len(shape) == 4
        return VideoInfo(shape[0] if batched else 1, 1, height, width, batched, True)
    batched = len(shape) == 5
    batch = shape[0] if batched else 1
    frames = shape[1] if batched else shape[0]
    return VideoInfo(batch, frames, height, width, batched, False)
