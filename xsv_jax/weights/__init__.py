"""The model that ships with xsv_jax: a small StreamVGGT trained here on procedural scenes.

``xsv-stream`` uses it when no ``--checkpoint`` is given, on the built-in scene
(:func:`xsv_jax.io.sources.open_source`, a held-out procedural scene). What it is, how it was
trained and what it scores are in ``docs/model_card.md``; it is not the released StreamVGGT
and makes no claim on real images.

In code: ``params, config = xsv_jax.load_shipped_model()``.

The model is a directory of the converted format (``config.json``, ``params.safetensors``;
read by :func:`xsv_jax.load_pretrained`) plus ``training.json`` (the run's config, step and
held-out evaluation; :func:`xsv_jax.training.export_model` writes all three).
"""

from __future__ import annotations

import json
import pathlib
from typing import Optional

__all__ = ["BUILTIN_MODEL", "builtin_image_hw", "builtin_model_dir", "builtin_training_info", "load_shipped_model"]

#: the name of the shipped model (its folder here)
BUILTIN_MODEL = "procedural_small"


def builtin_model_dir() -> pathlib.Path:
    """The shipped model's directory (``xsv_jax/weights/procedural_small``)."""
    return pathlib.Path(__file__).resolve().parent / BUILTIN_MODEL


def builtin_training_info() -> Optional[dict]:
    """The shipped model's ``training.json`` (run config, step, held-out evaluation), or None
    when this install has no shipped model."""
    path = builtin_model_dir() / "training.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text(encoding="utf-8"))


def builtin_image_hw() -> Optional[tuple[int, int]]:
    """``(H, W)`` the shipped model was trained at, or None without a shipped model."""
    info = builtin_training_info()
    return None if info is None else tuple(info["run_config"]["data"]["image_size"])


def load_shipped_model(*, skip=(), matmul_dtype: Optional[str] = None) -> tuple:
    """``params, config`` of the shipped model (:func:`xsv_jax.load_pretrained` of
    :func:`builtin_model_dir`); ``skip`` and ``matmul_dtype`` as there. Raises FileNotFoundError
    when this install has no shipped model."""
    from xsv_jax.loading import load_pretrained

    if builtin_training_info() is None:
        raise FileNotFoundError(f"this install has no shipped model ({builtin_model_dir()} is missing)")
    return load_pretrained(builtin_model_dir(), skip=skip, matmul_dtype=matmul_dtype)
