"""The PyTorch state_dict -> Flax params key map: one table, reviewable at a glance.

Flax module names mirror the PyTorch module names, so most keys map mechanically:

* ``a.b.c.weight`` becomes the path ``("a", "b", "c", <leaf>)``;
* a list index inside a name (``projects.0``, ``output_conv2.2``) becomes ``projects_0``;
  the repeated transformer blocks included: ``aggregator.frame_blocks.3.attn.qkv.weight`` ->
  ``("aggregator", "frame_blocks_3", "attn", "qkv", "kernel")`` (every repeated block is held per
  layer; see :mod:`xsv_jax.model.layers`).

What changes is the leaf: ``TRANSFORMS`` is the whole table of (key pattern -> Flax leaf name,
array transform). The first matching row wins.
"""

from __future__ import annotations

import re
from typing import Callable, NamedTuple

import numpy as np

__all__ = ["Rule", "TRANSFORMS", "Target", "flax_path_to_torch", "torch_key_to_flax"]


def _conv(w: np.ndarray) -> np.ndarray:  # [out, in, kh, kw] -> [kh, kw, in, out]
    return w.transpose(2, 3, 1, 0)


def _conv_t(w: np.ndarray) -> np.ndarray:  # ConvTranspose [in, out, kh, kw] -> [kh, kw, in, out]
    return w.transpose(2, 3, 0, 1)


def _same(w: np.ndarray) -> np.ndarray:
    return w


class Rule(NamedTuple):
    pattern: str  # regex on the torch key
    leaf: str  # Flax leaf name that replaces the last key segment
    transform: Callable[[np.ndarray], np.ndarray]
    inverse: Callable[[np.ndarray], np.ndarray]


def _inv_conv(w):  # [kh, kw, in, out] -> [out, in, kh, kw]
    return w.transpose(3, 2, 0, 1)


def _inv_conv_t(w):  # [kh, kw, in, out] -> [in, out, kh, kw]
    return w.transpose(2, 3, 0, 1)


# (torch key pattern, Flax leaf, transform, inverse). Order matters: first match wins.
TRANSFORMS: tuple[Rule, ...] = (
    # DPT resize_layers 0/1 are ConvTranspose2d (stride = kernel): kernel [kh, kw, in, out], no flip.
    Rule(r"_head\.(feature_extractor\.)?resize_layers\.[01]\.weight$", "kernel", _conv_t, _inv_conv_t),
    # Every other 4-D weight is a Conv2d.
    Rule(r"\.weight$:4", "kernel", _conv, _inv_conv),
    # nn.Linear: the kernel keeps torch's [out, in] layout (see xsv_jax.model.layers.Dense).
    Rule(r"\.weight$:2", "kernel", _same, _same),
    # LayerNorm / GroupNorm affine weight.
    Rule(r"\.weight$:1", "scale", _same, _same),
    Rule(r"\.bias$", "bias", _same, _same),
    # Everything else (LayerScale gamma, tokens, pos_embed, ...) keeps its name and value.
    Rule(r".*", "", _same, _same),
)


def _match(key: str, ndim: int) -> Rule:
    for rule in TRANSFORMS:
        pattern, _, rank = rule.pattern.partition("$:")
        if rank:
            if int(rank) == ndim and re.search(pattern + "$", key):
                return rule
        elif re.search(rule.pattern, key):
            return rule
    raise AssertionError("unreachable: the last rule matches everything")


_INDEX = re.compile(r"\.(\d+)(?=\.|$)")


class Target(NamedTuple):
    path: tuple[str, ...]  # Flax path of the leaf
    transform: Callable[[np.ndarray], np.ndarray]


def torch_key_to_flax(key: str, ndim: int) -> Target:
    """Maps one state_dict key (and the rank of its tensor) to its Flax path."""
    rule = _match(key, ndim)
    head, _, leaf = key.rpartition(".")
    head = _INDEX.sub(lambda m: "_" + m.group(1), head)
    path = tuple(p for p in head.split(".") if p) + ((rule.leaf or leaf),)
    return Target(path, rule.transform)


def flax_path_to_torch(path: tuple[str, ...], ndim: int) -> tuple[str, Callable]:
    """Inverse of :func:`torch_key_to_flax`: the torch key of a Flax leaf and the inverse transform."""
    *mods, leaf = path
    dotted = re.sub(r"_(\d+)(?=\.|$)", r".\1", ".".join(mods))
    torch_leaf = {"kernel": "weight", "scale": "weight"}.get(leaf, leaf)
    key = f"{dotted}.{torch_leaf}"
    return key, _match(key, ndim).inverse
