"""Bicubic resizing of depth maps as OpenCV's ``cv2.resize(..., interpolation=INTER_CUBIC)``.

The reference evaluation resizes each predicted depth map to the ground truth's size with
OpenCV's bicubic filter before the metrics. This is the same filter in NumPy, separable
(rows, then columns), without OpenCV:

* output pixel ``x`` samples the source at ``u = (x + 0.5) * (W_in / W_out) - 0.5``;
* taps ``floor(u) - 1 .. floor(u) + 2`` with Keys' cubic weights (``a = -0.75``) of
  ``f = u - floor(u)``::

      w(d) = (a + 2)|d|^3 - (a + 3)|d|^2 + 1        for |d| <= 1
      w(d) = a|d|^3 - 5a|d|^2 + 8a|d| - 4a          for 1 < |d| < 2

* taps outside the image repeat the border pixel; no antialiasing when shrinking.
"""

from __future__ import annotations

import numpy as np

__all__ = ["resize_cubic"]

_A = -0.75


def _cubic_weights(f: np.ndarray) -> np.ndarray:
    """Weights [N, 4] of the taps at offsets -1, 0, 1, 2 for fractional positions f [N]."""
    d = np.stack([1 + f, f, 1 - f, 2 - f], axis=1)
    near = ((_A + 2) * d - (_A + 3)) * d * d + 1
    far = ((_A * d - 5 * _A) * d + 8 * _A) * d - 4 * _A
    return np.where(d <= 1, near, far)


def _resize_axis(x: np.ndarray, size: int, axis: int) -> np.ndarray:
    """Resize ``x`` along ``axis`` to ``size`` samples with the cubic filter above."""
    n_in = x.shape[axis]
    u = (np.arange(size) + 0.5) * (n_in / size) - 0.5
    base = np.floor(u).astype(np.int64)
    w = _cubic_weights(u - base)  # [size, 4]
    idx = np.clip(base[:, None] + np.arange(-1, 3)[None, :], 0, n_in - 1)  # [size, 4]
    taps = np.take(x, idx, axis=axis)  # axis becomes [size, 4]
    shape = [1] * taps.ndim
    shape[axis], shape[axis + 1] = size, 4
    return np.sum(taps * w.reshape(shape), axis=axis + 1)


def resize_cubic(image: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Resize a [H, W] map to ``hw = (H_out, W_out)`` (OpenCV INTER_CUBIC rules, module docstring).

    Returns:
        [H_out, W_out] float64.
    """
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 2:
        raise ValueError(f"expected a [H, W] map, got shape {image.shape}")
    height, width = (int(v) for v in hw)
    if height <= 0 or width <= 0:
        raise ValueError(f"output size must be positive, got {hw}")
    if image.shape == (height, width):
        return image.copy()
    return _resize_axis(_resize_axis(image, height, 0), width, 1)
