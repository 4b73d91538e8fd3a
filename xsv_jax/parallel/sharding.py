"""Sharding over a device mesh: data-parallel streams and Megatron-style model parallelism.

A mesh has two named axes, ``"data"`` and ``"model"`` (either may have size 1):

* ``data`` splits the batch axis: of the video, of every cache array (axis 0) and of the
  track queries. Streams are independent, so this is exact.
* ``model`` splits each transformer block Megatron-style: ``attn.qkv`` and ``mlp.fc1`` by
  output features, ``attn.proj`` and ``mlp.fc2`` by input features (one all-reduce after each);
  the attention runs on the heads of each device and the KV cache is split by heads (axis 1
  of every K/V leaf), so a device holds ``1 / model`` of it.

Every parameter's placement comes from :data:`PARAM_RULES`, one table from the parameter path
(``aggregator/global_blocks_3/attn/qkv/kernel``) to a ``PartitionSpec``; a leaf no rule
names is replicated (norms, LayerScales, the DPT heads, the camera head's embeddings, the
track head). A dimension that the mesh axis does not divide is left whole.

Dense kernels are ``[out, in]`` (:class:`xsv_jax.model.layers.Dense`): output features are the
kernel's rows. The qkv kernel is ``[3C, C]`` with its rows laid out ``(q|k|v) x heads x
head_dim``, so a contiguous split of the rows does not hand each device whole heads. The rows
are split anyway (the weights spread over the devices) and :func:`heads` constrains q, k and v to whole heads
per device; XLA reshards the qkv activation between the two: one all-gather of ``N x 3C`` per
attention call (besides the two all-reduces of each block), the price of keeping the
checkpoint's layout.

The functions under ``jit`` (:func:`constrain`, :func:`heads`, :func:`constrain_state`) read
the mesh from the context (``with use(mesh)``) and do nothing outside one, so every code path
is the same program on one device.
"""

from __future__ import annotations

import contextlib
import re
from typing import Any, Optional, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA = "data"
MODEL = "model"

#: Parameter path (``/``-joined) regex -> the ``PartitionSpec`` of that leaf; first match wins.
PARAM_RULES: tuple[tuple[str, P], ...] = (
    (r"(^|/)attn/qkv/kernel$", P(MODEL, None)),
    (r"(^|/)attn/qkv/bias$", P(MODEL)),
    (r"(^|/)attn/proj/kernel$", P(None, MODEL)),
    (r"(^|/)mlp/fc1/kernel$", P(MODEL, None)),
    (r"(^|/)mlp/fc1/bias$", P(MODEL)),
    (r"(^|/)mlp/fc2/kernel$", P(None, MODEL)),
)


def make_mesh(data: Optional[int] = None, model: int = 1, devices: Optional[Sequence] = None) -> Mesh:
    """A ``("data", "model")`` mesh over ``devices`` (default: all visible devices).

    ``data`` defaults to ``len(devices) // model``; a mesh may use fewer devices than visible
    (the first ``data * model``).
    """
    devices = list(jax.devices() if devices is None else devices)
    if model <= 0 or (data is not None and data <= 0):
        raise ValueError(f"mesh axes must be positive, got data={data}, model={model}")
    data = len(devices) // model if data is None else data
    if data * model > len(devices) or data == 0:
        raise ValueError(f"a {data} x {model} mesh needs {max(data, 1) * model} devices, {len(devices)} visible")
    grid = np.asarray(devices[: data * model], dtype=object).reshape(data, model)
    return Mesh(grid, (DATA, MODEL), axis_types=(AxisType.Auto, AxisType.Auto))


def use(mesh: Optional[Mesh]):
    """Context that makes ``mesh`` the one the traced code shards over (nothing when None)."""
    return contextlib.nullcontext() if mesh is None else jax.set_mesh(mesh)


def fit_spec(shape: Sequence[int], spec: P, axis_sizes: dict) -> P:
    """``spec`` for an array of ``shape``: axes the mesh lacks, or that do not divide their
    dimension, are dropped (that dimension stays whole)."""
    out = []
    for dim, name in zip(shape, tuple(spec) + (None,) * (len(shape) - len(spec))):
        size = axis_sizes.get(name, 0) if name is not None else 0
        out.append(name if size and dim % size == 0 else None)
    while out and out[-1] is None:
        out.pop()
    return P(*out)


def _axis_sizes(mesh) -> dict:
    return dict(mesh) if isinstance(mesh, dict) else dict(mesh.shape)


# ------------------------------------------------------------------------------- params
def param_spec(path: str, shape: Sequence[int], mesh) -> P:
    """The placement of one parameter (``path`` like ``aggregator/frame_blocks_0/mlp/fc1/kernel``)
    on ``mesh`` (a mesh, or its axis sizes ``{name: size}``)."""
    for pattern, spec in PARAM_RULES:
        if re.search(pattern, path):
            return fit_spec(shape, spec, _axis_sizes(mesh))
    return P()


def _path_str(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in path)


def param_shardings(params: Any, mesh: Mesh) -> Any:
    """``NamedSharding`` of every leaf of ``params`` (arrays or ``jax.ShapeDtypeStruct``)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, leaf: NamedSharding(mesh, param_spec(_path_str(path), np.shape(leaf), mesh)), params
    )


def shard_params(params: Any, mesh: Optional[Mesh]) -> Any:
    """``params`` placed by :data:`PARAM_RULES` (unchanged when ``mesh`` is None; leaves
    already placed so are not copied)."""
    if mesh is None:
        return params
    return jax.device_put(params, param_shardings(params, mesh))


# ------------------------------------------------------------------------- cache / state
def state_spec(path, shape: Sequence[int], mesh) -> P:
    """Placement of one stream-state leaf outside a stored (quantized) K/V: a float K/V
    ``[B, heads, store, D]`` (a ``k`` / ``v`` field) by batch and heads, every other leaf with
    axes (ids, policy state, queries) by batch, scalars replicated. A stored K/V's leaves are
    placed as its format says (:func:`state_specs`)."""
    if not shape:
        return P()
    last = str(getattr(path[-1], "name", getattr(path[-1], "key", ""))) if path else ""
    if last in ("k", "v") and len(shape) == 4:
        return fit_spec(shape, P(DATA, MODEL), _axis_sizes(mesh))
    return fit_spec(shape, P(DATA), _axis_sizes(mesh))


def _is_stored(node: Any) -> bool:
    # a storage format's stored form (xsv_jax.kvcache.formats.StorageFormat) gives its leaves' specs
    return callable(getattr(node, "partition_specs", None))


def state_specs(state: Any, mesh) -> Any:
    """The ``PartitionSpec`` of every leaf of a stream state (or any cache tree), in a tree of
    the state's structure: a stored K/V's leaves from its format's ``partition_specs()`` (a
    leaf ``[B, heads, ...]`` by batch and heads, ``[B, ...]`` by batch), every other leaf by
    :func:`state_spec`; each fitted to its shape on ``mesh`` (a mesh or its axis sizes)."""
    sizes = _axis_sizes(mesh)

    def spec(path, node):
        if _is_stored(node):
            return jax.tree.map(lambda leaf, s: fit_spec(np.shape(leaf), s, sizes), node, node.partition_specs())
        return state_spec(path, np.shape(node), mesh)

    return jax.tree_util.tree_map_with_path(spec, state, is_leaf=_is_stored)


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """``NamedSharding`` of every leaf of a :class:`~xsv_jax.StreamState` (or any cache tree)."""
    return jax.tree.map(lambda s: NamedSharding(mesh, s), state_specs(state, mesh))


def shard_state(state: Any, mesh: Optional[Mesh]) -> Any:
    """A stream state placed on ``mesh`` (unchanged when None)."""
    if mesh is None:
        return state
    return jax.device_put(state, state_shardings(state, mesh))


def shard_batch(x, mesh: Optional[Mesh]):
    """An input with a leading batch axis (video, frame, queries) split over ``data``."""
    if mesh is None or x is None:
        return x
    return jax.device_put(x, NamedSharding(mesh, fit_spec(np.shape(x), P(DATA), _axis_sizes(mesh))))


# ------------------------------------------------------------------- inside jit (context)
def _context_mesh():
    mesh = jax.sharding.get_abstract_mesh()
    return None if mesh.empty else mesh


def constrain(x: jax.Array, *axes) -> jax.Array:
    """``x`` constrained to ``PartitionSpec(*axes)`` on the context mesh; ``x`` outside one."""
    mesh = _context_mesh()
    if mesh is None:
        return x
    return jax.lax.with_sharding_constraint(x, fit_spec(x.shape, P(*axes), _axis_sizes(mesh)))


def heads(x: jax.Array) -> jax.Array:
    """``[B, heads, N, D]`` with the batch over ``data`` and whole heads per ``model`` device."""
    return constrain(x, DATA, MODEL)


def constrain_state(state: Any) -> Any:
    """A stream state (inside ``jit``) kept in the layout of :func:`state_shardings`."""
    mesh = _context_mesh()
    if mesh is None:
        return state
    return jax.tree.map(jax.lax.with_sharding_constraint, state, state_specs(state, mesh))


def per_device_nbytes(tree: Any) -> int:
    """Bytes the first device holds of ``tree``'s arrays (its shards; a replicated leaf counts whole)."""
    total = 0
    for leaf in jax.tree.leaves(tree):
        shards = leaf.addressable_shards
        first = shards[0].device
        total += sum(s.data.nbytes for s in shards if s.device == first)
    return int(total)


__all__ = [
    "DATA",
    "MODEL",
    "PARAM_RULES",
    "constrain",
    "constrain_state",
    "fit_spec",
    "heads",
    "make_mesh",
    "param_shardings",
    "param_spec",
    "per_device_nbytes",
    "shard_batch",
    "shard_params",
    "shard_state",
    "state_shardings",
    "state_spec",
    "state_specs",
    "use",
]
