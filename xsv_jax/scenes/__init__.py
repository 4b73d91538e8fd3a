"""Procedural indoor scenes with exact ground truth (NumPy ray casting, no downloads).

One concept a module: ``layout`` (rooms, doorways, objects), ``raycast`` (exact ray / surface
intersection), ``shading`` (procedural textures and lighting), ``trajectories`` (camera paths)
and ``procedural`` (``ProceduralScene``, which puts them together). ``xsv_jax.scene`` is the
public front: ``procedural_scene``, ``procedural_frames`` and ``ProceduralScene`` are there.
"""

from xsv_jax.scenes.procedural import (
    CAMERA_CLEARANCE,
    PROCEDURAL_SPAN,
    TRAJECTORIES,
    ProceduralScene,
    procedural_frames,
    procedural_scene,
)

__all__ = [
    "ProceduralScene",
    "procedural_scene",
    "procedural_frames",
    "TRAJECTORIES",
    "PROCEDURAL_SPAN",
    "CAMERA_CLEARANCE",
]
