"""How a quantized cache stores its K or V: the storage-format protocol and its registry.

A storage format is one class: a ``flax.struct`` dataclass whose pytree fields are the stored
arrays (codes, scales, zero points, group ids, ...), subclassing :class:`StorageFormat`,
registered under a name with :func:`register_format`. ``xsv_jax.kvcache.quant.QUANT_MODES`` names a
format for K and one for V in each quantization mode (``"KCVT"``: ``("per_channel",
"per_token")``), and the cache (:mod:`xsv_jax.kvcache.cache`), the byte accounting
(``xsv_jax.cache_nbytes``) and the placement on a mesh (:mod:`xsv_jax.parallel.sharding`) reach the
stored arrays only through the methods below, so a new format is its class (and a
``QUANT_MODES`` row naming it), nothing else.

The protocol (``x_work`` ``[B, heads, Cap, D]`` a fixed-capacity work buffer whose slots
``[0, valid_len)`` are valid; ``bits``, ``group_size``, ``scale_dtype`` from the
:class:`~xsv_jax.kvcache.quant.Quantizer`):

* ``quantize(x_work, valid_len, *, bits, group_size, scale_dtype, return_values=False)``
  (classmethod): the stored form of all ``Cap`` slots (slots ``>= valid_len`` are garbage and
  must not change the valid slots' values); with ``return_values``, also the values the stored
  form dequantizes to, ``[B, heads, Cap, D]`` in ``x_work.dtype``, bit-equal to
  ``dequantize(x_work.dtype)`` of it.
* ``empty(batch, heads, work, store, head_dim, dtype, *, bits, group_size, scale_dtype)``
  (classmethod): the stored form of an empty cache of ``store`` slots whose tables are laid out
  for a ``work``-slot buffer, with the tree structure and shapes every later step produces.
* ``check(head_dim, *, bits, group_size, mode)`` (classmethod): raise a one-line
  ``ValueError`` when the format cannot store a ``head_dim``-wide attention with these settings
  (``mode``, the quantization mode's name, for the message); by default it can.
* ``gather(idx [B, keep])``: the stored form of the kept slots (the same for every head).
* ``dequantize(dtype)``: ``[B, heads, K, D]`` values in ``dtype``.
* ``logical_shape()``: ``(B, heads, K, D)``, the float tensor it represents.
* ``partition_specs()``: the same class with a ``PartitionSpec`` in place of every array:
  ``P("data", "model")`` for a leaf ``[B, heads, ...]``, ``P("data")`` for a leaf ``[B, ...]``
  (:func:`xsv_jax.parallel.sharding.state_shardings` fits them to the mesh).
* ``nbytes``: bytes held (by default the leaves' bytes).

Float (unquantized) K/V are not a format: they are stored as the ``[B, heads, store, D]``
arrays themselves (see :mod:`xsv_jax.kvcache.cache`).
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from xsv_jax.parallel.sharding import DATA, MODEL

__all__ = [
    "BATCH",
    "BATCH_HEADS",
    "StorageFormat",
    "format_names",
    "get_format",
    "is_stored",
    "logical_shape",
    "register_format",
    "tree_nbytes",
]

#: The placement of a stored leaf ``[B, heads, ...]``: batch over ``data``, heads over ``model``.
BATCH_HEADS = P(DATA, MODEL)
#: The placement of a stored leaf ``[B, ...]`` without a heads axis: batch over ``data``.
BATCH = P(DATA)

_FORMATS: dict[str, type] = {}


class StorageFormat:
    """Base class of the stored forms of a quantized K or V (the protocol is in the module
    docstring). Subclasses are ``flax.struct`` dataclasses registered with
    :func:`register_format`; ``name`` is the name they are registered under."""

    name: ClassVar[str] = ""

    @classmethod
    def quantize(
        cls,
        x_work: jax.Array,
        valid_len: jax.Array,
        *,
        bits: int,
        group_size: int,
        scale_dtype,
        return_values: bool = False,
    ):
        """``x_work [B, heads, Cap, D]`` (valid ``[0, valid_len)``) -> the stored form with ``K = Cap``
        (and its values ``[B, heads, Cap, D]`` with ``return_values``)."""
        raise NotImplementedError

    @classmethod
    def empty(
        cls,
        batch: int,
        heads: int,
        work: int,
        store: int,
        head_dim: int,
        dtype,
        *,
        bits: int,
        group_size: int,
        scale_dtype,
    ) -> "StorageFormat":
        """An empty cache's stored form: ``store`` slots of a ``work``-slot buffer of zeros,
        quantized with a valid length of 0 (the layout of every step's result).

        The zeros and the length pass through an optimization barrier: over constants XLA would
        evaluate the quantizer while it compiles, a cost that grows with the cache."""
        zero = jax.lax.optimization_barrier(jnp.zeros((), jnp.int32))
        zeros = jnp.broadcast_to(zero.astype(dtype), (batch, heads, work, head_dim))
        stored = cls.quantize(zeros, zero, bits=bits, group_size=group_size, scale_dtype=scale_dtype)
        if work == store:
            return stored
        return stored.gather(jnp.broadcast_to(jnp.arange(store, dtype=jnp.int32), (batch, store)))

    @classmethod
    def check(cls, head_dim: int, *, bits: int, group_size: int, mode: str) -> None:
        """Raise ``ValueError`` (one line) if a ``head_dim``-wide attention cannot be stored so."""

    def gather(self, idx: jax.Array) -> "StorageFormat":
        """The slots ``idx [B, keep]`` (the same for every head): the stored form with ``keep`` tokens."""
        raise NotImplementedError

    def dequantize(self, dtype=jnp.float32) -> jax.Array:
        """``[B, heads, K, D]`` values in ``dtype``."""
        raise NotImplementedError

    def logical_shape(self) -> tuple[int, ...]:
        """``(B, heads, K, D)``: the shape of the float tensor this stores (leaves may be arrays or
        ``jax.ShapeDtypeStruct``)."""
        raise NotImplementedError

    def partition_specs(self) -> "StorageFormat":
        """This stored form with :data:`BATCH_HEADS` or :data:`BATCH` in place of each array."""
        raise NotImplementedError

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored arrays (or ``jax.ShapeDtypeStruct`` leaves)."""
        return int(sum(np.dtype(x.dtype).itemsize * int(np.prod(x.shape)) for x in jax.tree.leaves(self)))


def register_format(name: str):
    """Class decorator: register a :class:`StorageFormat` subclass under ``name`` (which
    ``QUANT_MODES`` and :func:`get_format` use). A name already taken is refused."""

    def register(cls):
        if not (isinstance(cls, type) and issubclass(cls, StorageFormat)):
            raise TypeError(f"a storage format must subclass StorageFormat, got {cls!r}")
        if name in _FORMATS:
            raise ValueError(
                f"storage format {name!r} is already registered (by {_FORMATS[name].__name__}); "
                f"registered: {format_names()}"
            )
        cls.name = name
        _FORMATS[name] = cls
        return cls

    return register


def get_format(name: str) -> type:
    """The :class:`StorageFormat` class registered under ``name``."""
    try:
        return _FORMATS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown storage format {name!r}; registered: {format_names()}") from None


def format_names() -> tuple[str, ...]:
    """The registered storage formats' names, in registration order."""
    return tuple(_FORMATS)


def is_stored(x: Any) -> bool:
    """Whether ``x`` is a stored form of a registered kind (not a float array)."""
    return isinstance(x, StorageFormat)


def logical_shape(stored: Any) -> tuple[int, ...]:
    """``(B, heads, K, D)`` of a stored K or V: a format's :meth:`~StorageFormat.logical_shape`,
    or a float array's (or ``jax.ShapeDtypeStruct``'s) own shape."""
    return stored.logical_shape() if is_stored(stored) else tuple(stored.shape)


def tree_nbytes(tree: Any) -> int:
    """Bytes of ``tree``: each stored form's :attr:`~StorageFormat.nbytes`, each other array leaf's
    (arrays or ``jax.ShapeDtypeStruct``) size times itemsize."""

    def nbytes(x):
        return x.nbytes if is_stored(x) else np.dtype(x.dtype).itemsize * int(np.prod(x.shape))

    return int(sum(nbytes(x) for x in jax.tree.leaves(tree, is_leaf=is_stored)))
