"""The model's heads, one row each: the single list of heads the rest of the package reads.

Each :class:`Head` row names a head and says what is particular to it. From this table come:

* :class:`~xsv_jax.model.config.ModelConfig`'s head sections (one optional field per row, its default
  the released model's section), their validation, :meth:`~xsv_jax.model.config.ModelConfig.from_reference`,
  ``to_dict`` / ``from_dict`` and :meth:`~xsv_jax.model.config.ModelConfig.tiny`;
* the params tree (one subtree per row, named as the row) and :data:`xsv_jax.model.network.DENSE_HEADS`;
* the heads that ``load_pretrained(skip=...)`` and ``xsv-convert --skip`` may leave out
  (:data:`xsv_jax.loading.converted.HEADS`);
* the per-frame outputs that ``xsv-stream`` stores (``OUTPUT_KEYS`` of :mod:`xsv_jax.cli.stream`);
* the FLOP totals of :func:`xsv_jax.model.flops.flops_per_frame`;
* the modules whose matmuls stay float32 (:data:`xsv_jax.model.precision.FLOAT32_MODULES`).

A head's *kind* names the module that computes it and its config section class: ``"camera"``
(:mod:`xsv_jax.model.heads.camera`, :class:`~xsv_jax.model.config.CameraHeadConfig`), ``"dense"``
(:mod:`xsv_jax.model.heads.dpt`, :class:`~xsv_jax.model.config.DPTHeadConfig`) and ``"track"``
(:mod:`xsv_jax.model.heads.track`, :class:`~xsv_jax.model.config.TrackHeadConfig`). A new dense head is one
row of kind ``"dense"``; a new activation is one entry of :mod:`xsv_jax.model.heads.activations`.

This module imports nothing of the package, so every layer (the config included) can read it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional

__all__ = [
    "HEADS",
    "KINDS",
    "Head",
    "by_name",
    "dense_outputs",
    "float32_modules",
    "frame_outputs",
    "names",
    "skippable",
]

#: The kinds of head, each implemented once (see the module doc).
KINDS = ("camera", "dense", "track")


@dataclasses.dataclass(frozen=True)
class Head:
    """One head.

    Attributes:
      name: the :class:`~xsv_jax.model.config.ModelConfig` field, the params subtree, the checkpoint's
        key prefix and the reference schema's config section (all the same name).
      kind: one of :data:`KINDS`: the module that computes it and its config section class.
      outputs: the names of its outputs in ``forward`` / ``stream_*`` results. A dense head has
        two, the prediction and its confidence.
      released: the released model's section, as keyword arguments of the kind's config class
        (``{}``: its defaults); None: the released model has no such head (the field defaults to
        None, and configs, checkpoints and stores without it stay valid).
      tiny: the keyword arguments this head adds to the kind's small section in
        :meth:`~xsv_jax.model.config.ModelConfig.tiny` (None: ``tiny()`` leaves it out unless asked).
      skippable: ``load_pretrained(skip=...)`` and ``xsv-convert --skip`` may leave it out.
      stream_state: it carries state from one streamed frame to the next in
        :class:`~xsv_jax.stream.StreamState` (the camera trunk's caches, the track queries).
      needs_queries: its outputs exist only for query points (not part of every frame's outputs).
      flops: counted in :func:`xsv_jax.model.flops.flops_per_frame` (by its kind's formula).
      float32: its matmuls stay float32 under a bfloat16 matmul dtype (:mod:`xsv_jax.model.precision`).
    """

    name: str
    kind: str
    outputs: tuple[str, ...]
    released: Optional[Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    tiny: Optional[Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    skippable: bool = True
    stream_state: bool = False
    needs_queries: bool = False
    flops: bool = True
    float32: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"head {self.name!r}: unknown kind {self.kind!r}, one of {KINDS}")
        if not self.name.endswith("_head") or not self.name.isidentifier():
            raise ValueError(f"head {self.name!r}: a head's name is an identifier ending in '_head'")
        if self.kind == "dense" and len(self.outputs) != 2:
            raise ValueError(f"head {self.name!r}: a dense head has two outputs (prediction, confidence)")


#: Every head, in the order of the config's sections and the FLOP totals.
HEADS: tuple[Head, ...] = (
    Head(
        "camera_head",
        "camera",
        ("pose_enc",),
        tiny=dict(trans_act="linear", quat_act="linear", fl_act="relu"),
        stream_state=True,
        float32=True,
    ),
    Head(
        "depth_head",
        "dense",
        ("depth", "depth_conf"),
        released=dict(output_dim=2, activation="exp"),
        tiny=dict(output_dim=2, activation="exp"),
    ),
    Head(
        "point_head",
        "dense",
        ("world_points", "world_points_conf"),
        released=dict(output_dim=4, activation="inv_log"),
        tiny=dict(output_dim=4, activation="inv_log"),
    ),
    Head(
        "track_head",
        "track",
        ("track", "vis", "track_conf"),
        tiny=None,
        stream_state=True,
        needs_queries=True,
        flops=False,
    ),
)


def by_name(name: str) -> Head:
    """The row of head ``name``; KeyError naming the heads otherwise."""
    for head in HEADS:
        if head.name == name:
            return head
    raise KeyError(f"no head {name!r}; the heads are {names()}")


def names(kind: Optional[str] = None) -> tuple[str, ...]:
    """The heads' names (of one kind when given), in table order."""
    return tuple(h.name for h in HEADS if kind is None or h.kind == kind)


def dense_outputs() -> dict[str, tuple[str, str]]:
    """Dense head name -> (prediction, confidence) output names."""
    return {h.name: tuple(h.outputs) for h in HEADS if h.kind == "dense"}


def frame_outputs(released: bool = False) -> tuple[str, ...]:
    """The head outputs that every frame has (those of the heads that need no query points); with
    ``released``, only those of the heads the released model has."""
    return tuple(o for h in HEADS if not h.needs_queries and not (released and h.released is None) for o in h.outputs)


def skippable() -> tuple[str, ...]:
    """The heads a checkpoint load may leave out."""
    return tuple(h.name for h in HEADS if h.skippable)


def float32_modules() -> tuple[str, ...]:
    """The params subtrees whose matmuls stay float32."""
    return tuple(h.name for h in HEADS if h.float32)
