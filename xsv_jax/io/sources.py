"""Frame sources: image folders, videos, capture devices and the synthetic scene, read lazily.

Every source yields ``Frame(index, name, image)`` one at a time, already preprocessed like
``xsv_jax.images.load_and_preprocess_images(..., mode="crop", target=size)``
(``image`` [H, W, 3] float32 in [0, 1]), so nothing but the current frame is held.

What happens to a frame that cannot be read:

* image folder: the file is skipped with a warning that names it (the other files are
  independent of it); ``Source.skipped`` lists it;
* video file or capture device: the stream stops there with a warning (a decoder is not to
  be trusted after corrupt data); the frames before it have been yielded;
* no frame at all: ``ValueError`` with the first failure's message.
"""

from __future__ import annotations

import dataclasses
import itertools
import pathlib
import warnings
from typing import Callable, Iterator, NamedTuple, Optional

import numpy as np

from xsv_jax import images as image_utils

__all__ = [
    "BUILTIN_SCENE_SEED",
    "BUILTIN_SCENE_SPAN",
    "BUILTIN_SCENE_TRAJECTORY",
    "Frame",
    "Source",
    "builtin_scene",
    "open_source",
    "conform",
]

_STILL_ONLY = (".jpg", ".jpeg", ".bmp")  # image extensions that cannot hold several frames


class Frame(NamedTuple):
    """One preprocessed frame: its index in the source, a name, and [H, W, 3] float32 pixels."""

    index: int
    name: str
    image: np.ndarray


@dataclasses.dataclass
class Source:
    """A lazily read stream of frames.

    Attributes:
        kind: ``image_folder``, ``image``, ``video``, ``camera`` or ``synthetic_scene``.
        path: the file, folder or device it reads (None for the scene).
        frames: iterator of ``Frame``.
        length: how many frames it will yield at most, when known in advance (else None).
        ground_truth: for the built-in scene, ``index -> dict`` of the frame's ground truth
            (``ProceduralScene.render``); None otherwise.
        skipped: names of frames that could not be read and were skipped (filled while reading).
        stopped: why the stream ended before its end, if it did (filled while reading).
    """

    kind: str
    path: Optional[str]
    frames: Iterator[Frame]
    length: Optional[int] = None
    ground_truth: Optional[Callable[[int], dict]] = None
    skipped: list = dataclasses.field(default_factory=list)
    stopped: Optional[str] = None

    def info(self) -> dict:
        """JSON-able description for the run's summary."""
        out = {"kind": self.kind, "path": self.path}
        if self.skipped:
            out["skipped"] = list(self.skipped)
        if self.stopped:
            out["stopped"] = self.stopped
        return out


def conform(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Centre-pad (with 1.0) or centre-crop ``image`` [h, w, 3] to ``hw`` (H, W)."""
    out = np.ones(tuple(hw) + (3,), np.float32)
    h, w = image.shape[:2]
    ch, cw = min(h, hw[0]), min(w, hw[1])
    sy, sx = (h - ch) // 2, (w - cw) // 2
    dy, dx = (hw[0] - ch) // 2, (hw[1] - cw) // 2
    out[dy : dy + ch, dx : dx + cw] = image[sy : sy + ch, sx : sx + cw]
    return out


def _same_shape(frames: Iterator[Frame], where: str) -> Iterator[Frame]:
    """Frames brought to the first frame's shape (pad / crop), with one warning."""
    hw, warned = None, False
    for frame in frames:
        if hw is None:
            hw = frame.image.shape[:2]
        elif frame.image.shape[:2] != hw:
            if not warned:
                warnings.warn(
                    f"{where}: frame {frame.name} is {frame.image.shape[0]}x{frame.image.shape[1]}, "
                    f"not {hw[0]}x{hw[1]} like the first; such frames are centre-padded or cropped",
                    stacklevel=2,
                )
                warned = True
            frame = frame._replace(image=conform(frame.image, hw))
        yield frame


def _folder_frames(files: list, size: int, skipped: list) -> Iterator[Frame]:
    """Frames of image files; unreadable ones are skipped with a warning (held back until a
    frame has been read, so that a folder with no readable image is one error, not warnings)."""
    first_error, pending = None, []
    for index, path in files:
        try:
            image = image_utils.load_and_preprocess_images([path], mode="crop", target=size)[0]
        except (ValueError, OSError) as err:
            first_error = first_error or err
            skipped.append(path.name)
            pending.append(f"skipping {path.name}: {_one_line(err)}")
            if len(pending) < len(skipped):  # a frame was read before: warn now
                warnings.warn(pending.pop(), stacklevel=2)
            continue
        for message in pending:
            warnings.warn(message, stacklevel=2)
        pending = []
        yield Frame(index, path.name, image)
    if first_error is not None and len(skipped) == len(files):
        raise ValueError(f"no frame could be read ({_one_line(first_error)})")


def _decoded_frames(frames: Iterator, source: Source, limit_note: str) -> Iterator[Frame]:
    """Frames of a decoder; a decoding error after the first frame stops the stream cleanly."""
    yielded = 0
    while True:
        try:
            item = next(frames)
        except StopIteration:
            return
        except ValueError as err:
            if not yielded:
                raise
            source.stopped = f"{_one_line(err)} (after {yielded} frames)"
            warnings.warn(f"{limit_note}: stopping: {source.stopped}", stacklevel=2)
            return
        yielded += 1
        yield item


def _camera_frames(device: int, size: int) -> Iterator[Frame]:
    """Frames of capture device ``device`` through OpenCV (the ``video`` extra)."""
    try:
        import cv2
    except ImportError as err:
        raise ImportError(
            f"reading capture device {device} needs OpenCV: pip install "
            f"opencv-python-headless (or the package's video extra)"
        ) from err
    cap = cv2.VideoCapture(device)
    if not cap.isOpened():
        cap.release()
        raise ValueError(f"cannot open capture device {device}")

    def frames():
        try:
            for index in itertools.count():
                ok, bgr = cap.read()
                if not ok:
                    raise ValueError(f"capture device {device} delivered no frame {index}")
                rgb = np.ascontiguousarray(bgr[..., ::-1])
                yield Frame(index, f"camera{device}_{index:06d}", image_utils.preprocess_array(rgb, "crop", size)[0])
        finally:
            cap.release()

    return frames()


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


#: The built-in scene: the procedural scene of this seed (``xsv_jax.scene.procedural_frames``),
#: held out from the shipped model's training and evaluation seeds (``docs/model_card.md``).
BUILTIN_SCENE_SEED = 500_000
BUILTIN_SCENE_TRAJECTORY = "walk"
#: frames per pass along its path (then back, and so on: the stream never ends)
BUILTIN_SCENE_SPAN = 64


def scene_hw(width: int) -> tuple[int, int]:
    """(H, W) of the built-in scene at target width ``width``: square, as the shipped model
    was trained."""
    return width, width


def builtin_scene():
    """The built-in scene (a ``xsv_jax.scene.ProceduralScene``)."""
    from xsv_jax.scene import ProceduralScene

    return ProceduralScene.from_seed(BUILTIN_SCENE_SEED, BUILTIN_SCENE_TRAJECTORY)


def open_source(
    path: Optional[str],
    size: int,
    *,
    camera: Optional[int] = None,
    start: int = 0,
    stride: int = 1,
    max_frames: Optional[int] = None,
    frame_cap: Optional[int] = None,
    scene_seed: int = 0,
) -> Source:
    """Open a source of frames; nothing is decoded until its ``frames`` are iterated.

    Args:
        path: an image folder (files sorted by name), one image, a video or animated image;
            None (and no ``camera``): the built-in scene (:func:`builtin_scene`, endless, with
            its ground truth in ``Source.ground_truth``).
        size: target width, a positive multiple of 14.
        camera: capture device number instead of ``path`` (OpenCV).
        start: skip the source's first ``start`` frames.
        stride: then keep every ``stride``-th frame.
        max_frames: stop after this many frames (None: the whole source; the scene and a
            camera never end).
        frame_cap: without ``max_frames``, stop a folder or video after this many frames with
            a warning (None: no cap).

    Raises:
        ValueError, FileNotFoundError, NotADirectoryError, ImportError: bad settings, missing
            input, a device that does not open, no decoder for a video.
    """
    if size <= 0 or size % 14:
        raise ValueError(f"--size must be a positive multiple of 14 (the patch size), got {size}")
    if stride < 1 or start < 0 or (max_frames is not None and max_frames < 1):
        raise ValueError("--stride and --max-frames must be >= 1 and --start >= 0")
    cap = None if max_frames is not None else frame_cap
    limit = max_frames if max_frames is not None else cap
    if camera is not None:
        if path is not None:
            raise ValueError("give either an INPUT or --camera, not both")
        source = Source("camera", f"device {camera}", iter(()))
        frames = _camera_frames(camera, size)
        source.frames = _decoded_frames(itertools.islice(frames, start, None, stride), source, f"camera {camera}")
    elif path is None:
        hw, scene = scene_hw(size), builtin_scene()
        gen = (
            Frame(i, f"frame_{i:06d}", f["images"])
            for i, f in scene.frames(hw, BUILTIN_SCENE_SPAN, start=start, stride=stride)
        )
        source = Source("synthetic_scene", None, gen, ground_truth=lambda i: scene.render(i, hw, BUILTIN_SCENE_SPAN))
    else:
        src = pathlib.Path(path)
        if not src.exists():
            raise FileNotFoundError(f"input not found: {src}")
        if src.is_dir():
            files = list(enumerate(image_utils.list_image_files(src)))[start::stride]
            source = Source("image_folder", str(src), iter(()), length=len(files))
            source.frames = _folder_frames(files, size, source.skipped)
        elif src.suffix.lower() in _STILL_ONLY:
            source = Source("image", str(src), iter(()), length=1 if start == 0 else 0)
            source.frames = _folder_frames([(0, src)][start:], size, source.skipped)
        else:
            source = Source("video", str(src), iter(()))
            frames = (
                Frame(i, f"{src.stem}_{i:06d}", im)
                for i, im in image_utils.iter_video_frames(src, "crop", size, start=start, stride=stride)
            )
            source.frames = _decoded_frames(frames, source, src.name)
    frames = _same_shape(source.frames, source.path or source.kind)
    if limit is not None:
        frames = _capped(frames, limit, warn=cap is not None and max_frames is None, where=source.path)
        source.length = min(source.length, limit) if source.length is not None else limit
    source.frames = frames
    return source


def _capped(frames: Iterator[Frame], limit: int, warn: bool, where) -> Iterator[Frame]:
    """At most ``limit`` frames; with ``warn``, say so when the source had more."""
    for count, frame in enumerate(frames):
        if count == limit:
            if warn:
                warnings.warn(
                    f"{where} has more than {limit} frames; using the first {limit} "
                    f"(--max-frames N or --no-frame-cap to change)",
                    stacklevel=2,
                )
            return
        yield frame
