"""The heads' activations: one table per kind of output, name -> function.

The config sections name their activations by these keys (``DPTHeadConfig.activation`` /
``conf_activation``, ``CameraHeadConfig.trans_act`` / ``quat_act`` / ``fl_act``), the heads apply
the function found here, and :meth:`xsv_jax.model.config.ModelConfig.validate` accepts exactly these
names. A new activation is one entry in one table.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

__all__ = ["CONFIDENCE", "DENSE", "POSE", "inverse_log_transform"]

Array = jax.Array


def inverse_log_transform(y: Array) -> Array:
    """``sign(y) * expm1(|y|)``."""
    return jnp.sign(y) * jnp.expm1(jnp.abs(y))


def _norm_exp(xyz: Array) -> Array:
    d = jnp.maximum(jnp.linalg.norm(xyz, axis=-1, keepdims=True), 1e-8)
    return xyz / d * jnp.expm1(d)


def _norm(xyz: Array) -> Array:
    return xyz / jnp.linalg.norm(xyz, axis=-1, keepdims=True)


def _xy_inv_log(xyz: Array) -> Array:
    xy, z = xyz[..., :2], inverse_log_transform(xyz[..., 2:3])
    return jnp.concatenate([xy * z, z], axis=-1)


def _linear(x: Array) -> Array:
    return x


def _expp1(x: Array) -> Array:
    return 1 + jnp.exp(x)


#: A DPT head's prediction channels (``[..., D - 1]``), the reference's ``activate_head``.
DENSE: dict[str, Callable[[Array], Array]] = {
    "norm_exp": _norm_exp,
    "norm": _norm,
    "exp": jnp.exp,
    "relu": jax.nn.relu,
    "inv_log": inverse_log_transform,
    "xy_inv_log": _xy_inv_log,
    "sigmoid": jax.nn.sigmoid,
    "linear": _linear,
}

#: A DPT head's confidence channel: ``expp1`` is ``1 + exp``, ``expp0`` is ``exp``.
CONFIDENCE: dict[str, Callable[[Array], Array]] = {
    "expp1": _expp1,
    "expp0": jnp.exp,
    "sigmoid": jax.nn.sigmoid,
}

#: The camera head's translation, quaternion and field-of-view parts.
POSE: dict[str, Callable[[Array], Array]] = {
    "linear": _linear,
    "inv_log": inverse_log_transform,
    "exp": jnp.exp,
    "relu": jax.nn.relu,
}
