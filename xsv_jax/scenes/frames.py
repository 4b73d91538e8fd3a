"""What the fixed and the procedural scenes share: the frame-size rule and the endless stream."""

from __future__ import annotations

from typing import Callable, Iterator

__all__ = ["PATCH", "check_image_hw", "frame_stream"]

#: Frame sizes are multiples of the model's patch.
PATCH = 14


def check_image_hw(image_hw) -> tuple[int, int]:
    """``(H, W)`` as ints, or a ``ValueError`` unless both are positive multiples of :data:`PATCH`."""
    height, width = (int(v) for v in image_hw)
    if height <= 0 or width <= 0 or height % PATCH or width % PATCH:
        raise ValueError(f"image_hw must be positive multiples of {PATCH}, got {tuple(image_hw)}")
    return height, width


def frame_stream(
    render: Callable[[int], dict], image_hw, span: int, start: int, stride: int
) -> Iterator[tuple[int, dict]]:
    """Endless ``(index, render(index))`` for ``index = start, start + stride, ...``, each frame
    rendered when drawn; the arguments are checked when the stream is made."""
    check_image_hw(image_hw)
    if span < 1 or start < 0 or stride < 1:
        raise ValueError(
            f"span and stride must be >= 1 and start >= 0, got span={span}, stride={stride}, start={start}"
        )
    return _endless(render, start, stride)


def _endless(render, index: int, stride: int):
    while True:
        yield index, render(index)
        index += stride
