"""The whole model: parameter initialisation and the all-frames-at-once forward.

``params`` is a plain nested dict with one subtree per reference module: ``aggregator`` and one
per head of :data:`xsv_jax.model.heads.registry.HEADS` (``camera_head``, ``depth_head``, ``point_head``,
``track_head``; see :mod:`xsv_jax.loading.keymap`).
"""

from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from xsv_jax import images as image_utils
from xsv_jax.model.aggregator import causal_frame_mask, embed_frames, init_aggregator, layers_needed, run_layers
from xsv_jax.model.config import ModelConfig
from xsv_jax.model.heads import registry
from xsv_jax.model.heads.camera import camera_batch, init_camera_head
from xsv_jax.model.heads.dpt import DPTHead
from xsv_jax.model.heads.track import TrackHead
from xsv_jax.parallel import sharding

__all__ = [
    "DENSE_HEADS",
    "abstract_params",
    "dense_heads",
    "forward",
    "forward_batched",
    "init_params",
    "prepare_inputs",
    "prepare_queries",
    "random_params",
    "track_outputs",
]

Array = jax.Array

#: The dense (DPT) heads: ``ModelConfig`` field / params subtree -> (prediction, confidence)
#: output names, read from :data:`xsv_jax.model.heads.registry.HEADS` (a new dense head is one row there).
DENSE_HEADS: dict[str, tuple[str, str]] = registry.dense_outputs()


def init_params(config: ModelConfig, key: Array, image_hw: Optional[tuple[int, int]] = None) -> dict:
    """Random params with the checkpoint's tree and shapes (jit-compiled).

    ``image_hw`` only sizes the dummy inputs used to trace the modules (default: 2x2 patches);
    the params do not depend on it. Use :func:`abstract_params` for the abstract tree without
    allocating anything.
    """
    image_hw = tuple(image_hw) if image_hw else _dummy_hw(config)
    return _init_params_jit(key, config, image_hw)


def _dummy_hw(config: ModelConfig) -> tuple[int, int]:
    """Smallest image that traces every module (the track head's pyramid halves H/2 repeatedly)."""
    p = config.patch_size
    side = 2 * p
    if config.track_head is not None:
        side = max(side, p * -(-(2**config.track_head.corr_levels) // p))
    return side, side


@functools.partial(jax.jit, static_argnames=("config", "image_hw"))
def _init_params_jit(key: Array, config: ModelConfig, image_hw: tuple[int, int]) -> dict:
    return _init_params(config, key, image_hw)


def _init_params(config: ModelConfig, key: Array, image_hw: tuple[int, int]) -> dict:
    keys = jax.random.split(key, 5)
    params = {"aggregator": init_aggregator(config, keys[0], image_hw)}
    if config.camera_head is not None:
        params["camera_head"] = init_camera_head(config.camera_head, keys[1])
    n = config.tokens_per_frame(image_hw)
    dummy = {
        i: jnp.zeros((1, 1, n, 2 * config.aggregator.embed_dim), jnp.float32) for i in range(config.aggregator.depth)
    }
    start = config.aggregator.patch_start_idx
    for name, k in zip(DENSE_HEADS, jax.random.split(keys[2], len(DENSE_HEADS))):
        head = getattr(config, name)
        if head is not None:
            params[name] = DPTHead(head).init(k, dummy, image_hw, start)["params"]
    if config.track_head is not None:
        queries = jnp.zeros((1, 1, 2), jnp.float32)
        params["track_head"] = TrackHead(config.track_head).init(keys[4], dummy, image_hw, start, queries)["params"]
    return params


def random_params(config: ModelConfig, seed: int = 0, method: str = "numpy") -> dict:
    """Random params for ``config`` (jax arrays, the checkpoint's tree and shapes).

    Args:
      config: a :class:`~xsv_jax.ModelConfig`.
      seed: the random seed.
      method: ``"numpy"`` (fast: fills :func:`abstract_params` with NumPy draws: lecun-scaled
        uniform kernels, zero biases, unit norm scales, the modules' LayerScale values, small
        tokens) or ``"flax"`` (:func:`init_params`, the modules' own initialisers; compiles the
        whole init, slow on a small CPU).
    """
    if method == "flax":
        return init_params(config, jax.random.PRNGKey(seed))
    if method != "numpy":
        raise ValueError(f"method must be 'numpy' or 'flax', got {method!r}")
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map_with_path(
        lambda path, leaf: jax.device_put(_random_leaf(tuple(k.key for k in path), tuple(leaf.shape), rng)),
        abstract_params(config),
    )


def _random_leaf(path: tuple, shape: tuple, rng: np.random.Generator) -> np.ndarray:
    name = path[-1]
    if name == "kernel" and len(shape) == 2:
        # A dense [out, in] kernel is drawn as its [in, out] transpose: the draws, and so a seed's
        # model, do not depend on the layout the kernel is stored in.
        return np.ascontiguousarray(_uniform(shape[::-1], 1.0 / np.sqrt(max(shape[1], 1)), rng).T)
    if name == "kernel":
        return _uniform(shape, 1.0 / np.sqrt(max(int(np.prod(shape[:-1])), 1)), rng)
    if name in ("bias", "mask_token", "empty_pose_tokens"):
        return np.zeros(shape, np.float32)
    if name == "scale":
        return np.ones(shape, np.float32)
    if name == "gamma":  # LayerScale: 1.0 in DINO, 0.01 elsewhere (the modules' init values)
        return np.full(shape, 1.0 if "patch_embed" in path else 0.01, np.float32)
    return _uniform(shape, 0.02, rng)


def _uniform(shape: tuple, std: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean uniform draws of standard deviation ``std`` (in place: fast for 1 B params)."""
    x = rng.random(shape, dtype=np.float32)
    x -= np.float32(0.5)
    x *= np.float32(std * np.sqrt(12.0))
    return x


def abstract_params(config: ModelConfig) -> dict:
    """The params tree as ``jax.ShapeDtypeStruct`` leaves (no allocation).

    Traced once per config and process (the containers are new on every call; the leaves are
    immutable and shared)."""
    return jax.tree.map(lambda leaf: leaf, _abstract_params(config))


@functools.lru_cache(maxsize=16)
def _abstract_params(config: ModelConfig) -> dict:
    return jax.eval_shape(lambda: _init_params(config, jax.random.PRNGKey(0), _dummy_hw(config)))


def dense_heads(params: dict, inter: dict, config: ModelConfig, image_hw) -> dict:
    """The dense heads (:data:`DENSE_HEADS`) on aggregator intermediates ``{layer: [B, S, N, 2C]}``:
    ``depth [B, S, H, W, 1]``, ``depth_conf [B, S, H, W]``, ``world_points [B, S, H, W, 3]``, ..."""
    out = {}
    start = config.aggregator.patch_start_idx
    for name, (pred_name, conf_name) in DENSE_HEADS.items():
        head = getattr(config, name)
        if head is not None:
            out[pred_name], out[conf_name] = DPTHead(head).apply({"params": params[name]}, inter, image_hw, start)
    return out


def track_outputs(params, inter, config, video, query_points):
    """Track head on intermediates; ``video`` ``[B, S, H, W, 3]`` only supplies (H, W)."""
    tracks, vis, conf = TrackHead(config.track_head).apply(
        {"params": params["track_head"]}, inter, video.shape[2:4], config.aggregator.patch_start_idx, query_points
    )
    return {"track": tracks[-1], "vis": vis, "track_conf": conf}


def forward_batched(
    params,
    video,
    query_points,
    *,
    config: ModelConfig,
    causal: bool,
    return_intermediates: bool = False,
    remat: bool = False,
) -> dict:
    """The pure all-frames forward on prepared inputs (``video [B, S, H, W, 3]``, queries ``[B, Q, 2]``
    or None); :func:`forward` validates, jit-compiles and calls it. Traceable (for losses)."""
    b, s, h, w, _ = video.shape
    tokens = embed_frames(params["aggregator"], video, config, remat=remat)
    n = tokens.shape[2]
    keep = (
        tuple(range(config.aggregator.depth))
        if return_intermediates
        else layers_needed(config, track=query_points is not None)
    )
    mask = jnp.asarray(causal_frame_mask(s, n)) if causal else None
    inter, _ = run_layers(params["aggregator"], tokens, config, (h, w), keep=keep, global_mask=mask, remat=remat)
    out = {}
    if config.camera_head is not None:
        last = inter[config.aggregator.depth - 1]
        poses = camera_batch(params["camera_head"], last[:, :, 0], config.camera_head, causal=causal, remat=remat)
        out["pose_enc"] = poses[-1]
        if return_intermediates:
            out["pose_enc_iters"] = jnp.moveaxis(poses, 0, -2)
    out.update(dense_heads(params, inter, config, (h, w)))
    if query_points is not None:
        out.update(track_outputs(params, inter, config, video, query_points))
    if return_intermediates:
        out["intermediates"] = jnp.stack([inter[i] for i in range(config.aggregator.depth)], axis=0)
    return out


@functools.partial(jax.jit, static_argnames=("config", "causal", "return_intermediates", "remat"))
def _forward_jit(params, video, query_points, config, causal, return_intermediates, remat):
    return forward_batched(
        params,
        video,
        query_points,
        config=config,
        causal=causal,
        return_intermediates=return_intermediates,
        remat=remat,
    )


def forward(
    params: dict,
    video,
    *,
    config: ModelConfig = ModelConfig(),
    causal: bool = True,
    query_points=None,
    return_intermediates: bool = False,
    remat: bool = False,
    mesh=None,
) -> dict:
    """All frames at once.

    Args:
      params: the model params.
      video: ``[S, H, W, 3]`` or ``[B, S, H, W, 3]`` float RGB in [0, 1].
      causal: True is StreamVGGT's batch forward (frame-causal global attention, camera trunk
        causal per iteration); False is offline VGGT (global attention over all frames).
      query_points: optional ``[N, 2]`` / ``[B, N, 2]`` pixel (x, y) on the first frame.
      return_intermediates: also return every aggregator layer (``[depth, B, S, N, 2C]``) and
        every camera iteration (``pose_enc_iters [B, S, iters, 9]``).
      remat: rematerialise each block in the backward pass (training memory).
      mesh: a ``("data", "model")`` mesh (:func:`xsv_jax.make_mesh`): the batch over ``data``,
        heads and MLP units over ``model`` (:mod:`xsv_jax.parallel.sharding`).

    Returns a dict: ``pose_enc [..., S, 9]``, ``depth [..., S, H, W, 1]``, ``depth_conf``,
    ``world_points [..., S, H, W, 3]``, ``world_points_conf``; with query points ``track
    [..., S, N, 2]``, ``vis``, ``track_conf``. The leading B only when given.
    """
    video, qp, batched = prepare_inputs(video, query_points, config)
    with sharding.use(mesh):
        out = _forward_jit(
            sharding.shard_params(params, mesh),
            sharding.shard_batch(video, mesh),
            sharding.shard_batch(qp, mesh),
            config,
            causal,
            return_intermediates,
            remat,
        )
    if not batched:
        out = {k: (v[:, 0] if k == "intermediates" else v[0]) for k, v in out.items()}
    return out


def prepare_inputs(video, query_points, config: ModelConfig):
    """Validates a video and its queries: ``(video [B, S, H, W, 3], queries [B, Q, 2] or None, batched)``."""
    info = image_utils.validate_video(video, patch_size=config.patch_size)
    video = jnp.asarray(video)
    if not info.batched:
        video = video[None]
    return video, prepare_queries(query_points, video.shape[0], config), info.batched


def prepare_queries(query_points, batch: int, config: ModelConfig):
    """Query points as ``[B, Q, 2]`` float32 pixels (x, y), or None; clear errors otherwise."""
    if query_points is None:
        return None
    if config.track_head is None:
        raise ValueError("query_points were given but the config has no track head")
    qp = jnp.asarray(query_points, jnp.float32)
    if qp.ndim == 2:
        qp = jnp.broadcast_to(qp[None], (batch, *qp.shape))
    if qp.ndim != 3 or qp.shape[-1] != 2 or qp.shape[0] != batch:
        raise ValueError(
            f"query_points must be [N, 2] or [B={batch}, N, 2] pixel (x, y), got {tuple(np.shape(query_points))}"
        )
    return qp
