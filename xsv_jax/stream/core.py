"""Streaming inference: a stream takes its frames a chunk at a time through a fixed-shape KV cache.

A chunk
-------
Every entry point runs one pure function, :func:`chunk_step`: ``c`` frames ``[c, B, H, W, 3]``
of a stream, from one :class:`StreamState` to the next (the same pytree structure, shapes and
dtypes, so a loop over chunks compiles once). :func:`stream_step` is a chunk of one frame (the
program of :func:`stream_chunk` with ``c = 1``), :func:`stream_chunk` and ``xsv-stream
--frames-per-step c`` take ``c`` frames, and :func:`stream_scan` runs a whole video as a
``lax.scan`` of chunks inside one ``jit``.

In a chunk, the DINO patch embedding, every aggregator block's GEMMs and the dense heads run on
the ``c`` frames at once (each weight read once per chunk instead of once per frame,
``docs/benchmark.md``), while every cache takes the frames one by one, in order
(:class:`xsv_jax.kvcache.cache.FrameChunk`): frame ``i`` attends over the frames before it exactly as
it would in a chunk of its own. The camera head and tracking step frame by frame. The outputs
are those of ``c`` one-frame chunks up to float rounding (XLA may round a batched op
differently).

A frame the stream does not store -- a padding frame (``present`` False) or, with
``skip_nonfinite``, a frame with a non-finite pixel or whose tokens turn non-finite -- runs but
leaves the state as it found it, and comes out with ``frame_valid`` False. One frame alone
reaches no other frame: it goes through the caches once and the state before it is restored
if it is not to be stored (:func:`_one_try`). In a longer chunk frame ``i`` has reached the
frames after it by the time its tokens are seen, so the chunk runs again from the state before
it without that frame (:func:`_store_finite_frames`). A frame past the capacity of an
unbounded cache gives NaN outputs instead of overwriting the cache. A policy whose layers share
one budget (``infinite``, ``ovggt``) takes one frame a chunk (:func:`chunk_frames`).

Every entry point reaches its jitted program through :class:`_Program`: the inputs placed on
a mesh (:mod:`xsv_jax.parallel.sharding`), the ``jit``, and the compiled programs kept by
:func:`compile_step`, :func:`compile_chunk` and :func:`compile_scan`; the outputs' shape for
the caller is the entry point's (:func:`_run_chunk`, :func:`_run_scan`).
"""

from __future__ import annotations

import atexit
import dataclasses
import functools
import numbers
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from xsv_jax import images as image_utils
from xsv_jax.kvcache import cache as kvcache
from xsv_jax.kvcache import formats
from xsv_jax.kvcache.cache import CacheConfig, FrameChunk, KVCache
from xsv_jax.model.aggregator import add_special_tokens, layers_needed, patch_tokens, run_layers
from xsv_jax.model.config import ModelConfig
from xsv_jax.model.heads.camera import camera_stream
from xsv_jax.model.network import dense_heads, prepare_inputs, prepare_queries, track_outputs
from xsv_jax.parallel import sharding

__all__ = [
    "CachePass",
    "CompiledChunk",
    "CompiledScan",
    "CompiledStep",
    "PER_FRAME_KEYS",
    "SCAN_CHUNK",
    "StreamState",
    "cache_bytes_in_use",
    "cache_nbytes",
    "check_chunk",
    "chunk_frames",
    "chunk_step",
    "clear_programs",
    "compile_chunk",
    "compile_scan",
    "compile_step",
    "compiled_programs",
    "format_bytes",
    "init_state",
    "memory_summary",
    "scan_frames",
    "stream_chunk",
    "stream_scan",
    "stream_step",
]

Array = jax.Array


@struct.dataclass
class StreamState:
    """Everything a stream carries from one frame to the next.

    Attributes:
      frame: int32 ``[]`` frames stored so far (a skipped non-finite frame does not count).
      global_kv: the aggregator's global-attention caches, one
        :class:`~xsv_jax.kvcache.cache.LayerCache` per layer (``depth`` of them).
      camera_kv: the camera trunk caches (``trunk_depth``), or None without a camera head.
      queries: ``[B, Q, 2]`` track queries for the next frame, or None.
      frame_hw: static ``(H, W)`` of the stream's frames.
    """

    frame: Array
    global_kv: KVCache
    camera_kv: Optional[KVCache]
    queries: Optional[Array]
    frame_hw: tuple[int, int] = struct.field(pytree_node=False)

    @property
    def batch(self) -> int:
        leaf = jax.tree.leaves(self.global_kv[0].k)[0]
        return int(leaf.shape[0])


def _check_layout(config: ModelConfig, cache: CacheConfig, image_hw, max_frames: Optional[int]) -> int:
    """Tokens per frame, after the clear errors for settings that cannot work."""
    n = config.tokens_per_frame(image_hw)
    if not cache.bounded and not max_frames:
        raise ValueError(f"policy={cache.policy!r} needs max_frames: the cache holds every frame of the stream")
    cache.check_tokens(n, config.aggregator.head_dim, "aggregator")
    if config.camera_head is not None:
        cache.check_tokens(1, config.camera_head.head_dim, "camera trunk")
    return n


def init_state(
    config: ModelConfig,
    cache: CacheConfig = CacheConfig(),
    *,
    image_hw,
    batch: int = 1,
    max_frames: Optional[int] = None,
    query_points=None,
    mesh=None,
) -> StreamState:
    """An empty stream for frames of ``image_hw`` = (H, W).

    ``max_frames``: the frames the stream will take in at most (None: unknown). Required for
    ``policy="unbounded"`` (its capacity). A policy that keeps everything until its budget is
    full (``xstream``, ``sliding_window``, ``sink_window``) sizes each cache by it where that
    is less than the budget (the camera trunk's, ``4 * max_frames`` slots a layer, almost
    always): the same outputs in less memory; a frame past ``max_frames`` then gives NaN
    outputs, as under ``unbounded``. The other bounded policies ignore it.
    ``query_points`` (``[Q, 2]`` or ``[B, Q, 2]`` pixels) start tracking. With ``mesh``
    (:func:`xsv_jax.make_mesh`) the caches are placed on it: batch over ``data``, heads over
    ``model`` (:mod:`xsv_jax.parallel.sharding`).
    """
    h, w = (int(x) for x in image_hw)
    p = config.patch_size
    if h % p or w % p or h <= 0 or w <= 0:
        raise ValueError(f"image_hw {(h, w)} must be positive multiples of the patch size {p}")
    if max_frames is not None:
        if isinstance(max_frames, bool) or not isinstance(max_frames, numbers.Integral) or max_frames < 1:
            raise ValueError(f"max_frames must be None or an int >= 1, got {max_frames!r}")
        max_frames = int(max_frames)
    n = _check_layout(config, cache, (h, w), max_frames)
    agg = config.aggregator
    global_kv = kvcache.init_kv_cache(
        cache,
        layers=agg.depth,
        batch=batch,
        heads=agg.num_heads,
        head_dim=agg.head_dim,
        tokens_per_call=n,
        max_calls=max_frames,
        shared_budget=True,
        frame_layout=(agg.patch_start_idx, (h // p, w // p), (h, w)),
    )
    camera_kv = None
    if config.camera_head is not None:
        cam = config.camera_head
        camera_kv = kvcache.init_kv_cache(
            cache,
            layers=cam.trunk_depth,
            batch=batch,
            heads=cam.num_heads,
            head_dim=cam.head_dim,
            tokens_per_call=1,
            max_calls=None if max_frames is None else max_frames * cam.num_iterations,
            trunk_iterations=cam.num_iterations,
        )
    queries = prepare_queries(query_points, batch, config)
    state = StreamState(jnp.zeros((), jnp.int32), global_kv, camera_kv, queries, (h, w))
    return sharding.shard_state(state, mesh)


def _all_finite(*xs) -> Array:
    ok = jnp.ones((), bool)
    for x in xs:
        ok &= jnp.all(jnp.isfinite(x))
    return ok


def _select(valid: Array, new, old):
    return jax.tree.map(lambda a, b: jnp.where(valid, a, b), new, old)


def _keep_family_if(valid: Array, new: Optional[KVCache], old: Optional[KVCache]) -> Optional[KVCache]:
    return None if new is None else tuple(a.keep_if(valid, b) for a, b in zip(new, old))


def _keep_if(valid: Array, new: StreamState, old: StreamState) -> StreamState:
    """``new`` where ``valid``, else ``old`` (a skipped frame leaves the stream as it was)."""
    return new.replace(
        frame=jnp.where(valid, new.frame, old.frame),
        global_kv=_keep_family_if(valid, new.global_kv, old.global_kv),
        camera_kv=_keep_family_if(valid, new.camera_kv, old.camera_kv),
        queries=_select(valid, new.queries, old.queries),
    )


# ------------------------------------------------------------------------------ the chunk step
class CachePass(NamedTuple):
    """A chunk of ``c`` frames after the caches (:func:`_through_caches`); a pytree.

    Attributes:
      state: the :class:`StreamState` after the chunk.
      out: ``{name: [c, B, ...]}`` the recurrent heads' outputs (``pose_enc``; ``track``,
        ``vis``, ``track_conf`` when tracking), before the dense heads.
      inter: ``{layer: [B, c, N, 2C]}`` the aggregator intermediates the heads read.
      tokens_finite: bool ``[c]``, whether each frame's last-layer tokens and pose are finite.
      cache_len: int32 ``[c]``, the global caches' valid slots after each frame.
    """

    state: StreamState
    out: dict
    inter: dict
    tokens_finite: Array
    cache_len: Array


def check_chunk(chunk) -> int:
    """``chunk`` (frames a step) as an int, or a one-line ``ValueError`` unless a whole number >= 1."""
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise ValueError(f"chunk must be a whole number of frames >= 1, got {chunk!r}")
    return int(chunk)


def chunk_frames(policy, chunk: int) -> int:
    """The frames a chunk takes under ``policy`` (a :class:`~xsv_jax.kvcache.policies.CachePolicy`) when
    ``chunk`` are asked for: ``chunk``, or 1 for a policy whose layers share one budget
    (``shares_budget``: each frame's budgets are planned from every layer of the frame before,
    :func:`xsv_jax.kvcache.cache.begin_frame`)."""
    chunk = check_chunk(chunk)
    return 1 if policy.shares_budget else chunk


def _one_try(c: int) -> bool:
    """Whether a chunk of ``c`` frames goes through the caches once with every frame taken in,
    the state before it restored afterwards if its frame is not to be stored: for one frame,
    which reaches no other frame. A longer chunk tells its caches which frames to take in and,
    with ``skip_nonfinite``, runs again without a frame found non-finite
    (:func:`_store_finite_frames`)."""
    return c == 1


def chunk_step(
    params,
    state: StreamState,
    frames: Array,
    config: ModelConfig,
    *,
    skip_nonfinite: bool = True,
    present: Optional[Array] = None,
) -> tuple[StreamState, dict]:
    """The streaming core: ``c`` frames ``frames [c, B, H, W, 3]`` of a stream through the model
    and its caches, as the module doc's "A chunk" says. Pure and traceable (every entry point
    jit-compiles it, :func:`scan_frames` scans it); differentiable (see :func:`scan_frames`).

    ``present``: bool ``[c]``, False for padding frames (None: every frame is present).
    Returns ``(state after the chunk, out {name: [c, B, ...]})``: the keys of
    :func:`stream_step` with a leading frame axis (``cache_len``, ``frame_valid`` ``[c]``).
    """
    c, hw = frames.shape[0], frames.shape[2:4]
    if chunk_frames(state.global_kv[0].spec.policy, c) != c:
        raise ValueError(
            f"policy {state.global_kv[0].spec.policy.name!r} plans every layer's budget frame by "
            f"frame: it streams one frame at a time (got a chunk of {c} frames)"
        )
    present = jnp.ones((c,), bool) if present is None else present
    patches = patch_tokens(params["aggregator"], jnp.moveaxis(frames, 0, 1), config)  # [B, c, P, C]
    passed, stored = _cached_chunk(params, state, frames, patches, config, skip_nonfinite, present)
    overflow = _overflowed(state, stored, config)
    out = _poisoned(overflow, passed.out)
    heads = dense_heads(params, {i: passed.inter[i] for i in layers_needed(config)}, config, hw)
    new_state = _after_predictions(passed.state, heads, out, hw)
    out.update(_poisoned(overflow, {k: jnp.moveaxis(v, 1, 0) for k, v in heads.items()}))  # [c, B, ...]
    return new_state, out


def _after_predictions(state: StreamState, heads: dict, out: dict, image_hw) -> StreamState:
    """The state after a stored frame for a cache policy that reads the heads' predictions of it
    (``"predictions"`` in its signals; such a policy streams one frame a chunk): its depth
    ``[B, H, W]`` and pose encoding ``[B, 9]`` (:func:`xsv_jax.kvcache.cache.end_frame`)."""
    if "predictions" not in state.global_kv[0].spec.policy.signals:
        return state
    depth = heads["depth"][:, -1, ..., 0] if "depth" in heads else None
    pose = out["pose_enc"][-1] if "pose_enc" in out else None
    kv = kvcache.end_frame(state.global_kv, depth, pose, image_hw)
    camera_kv = kvcache.sync_anchors(state.camera_kv, kvcache.anchor_registrations(kv))  # coverage anchors
    return _keep_if(out["frame_valid"][-1], state.replace(global_kv=kv, camera_kv=camera_kv), state)


def _frame_heads(
    params,
    config: ModelConfig,
    camera_kv: Optional[KVCache],
    queries: Optional[Array],
    frame: Array,
    inter: dict,
    index: Array,
    registrations: Optional[Array] = None,
):
    """The heads that carry a state from frame to frame, on one frame: the camera head (its
    trunk caches) and tracking (its queries: the reference feeds a frame's track back as the
    next frame's query).

    ``frame [B, H, W, 3]``; ``inter {layer: [B, 1, N, 2C]}`` (the last layer, and the track
    head's); ``index`` int32 ``[]``: the frame's place in the stream; ``registrations``: the global
    layers' history-anchor registrations after the frame's aggregator (int32 ``[]``, or None),
    which a camera trunk that follows them (OVGGT's) takes before the head and syncs its anchor
    zone to after it (:func:`xsv_jax.kvcache.cache.sync_anchors`). Returns ``(camera_kv,
    queries, out, tokens_finite)``: ``out`` per frame without the dense heads, and whether the
    frame's last-layer tokens and pose are finite (bool ``[]``).
    """
    last = inter[config.aggregator.depth - 1]
    out = {}
    if config.camera_head is not None:
        camera_kv = kvcache.begin_frame(camera_kv, registrations)
        poses, camera_kv = camera_stream(params["camera_head"], last[:, :, 0], config.camera_head, camera_kv, index)
        camera_kv = kvcache.sync_anchors(camera_kv, registrations)  # fixed-interval anchors
        out["pose_enc"] = poses[-1][:, 0]
    if queries is not None:
        tr = track_outputs(params, inter, config, frame[:, None], queries)
        out.update({k: v[:, 0] for k, v in tr.items()})
        queries = out["track"]
    # Non-finite K/V of a frame reach its own last-layer tokens (its queries always attend to
    # its own keys), so a finite frame with finite last-layer tokens stored finite K/V.
    return camera_kv, queries, out, _all_finite(last, out.get("pose_enc", last))


def _through_caches(
    params, state: StreamState, frames: Array, patches: Array, config: ModelConfig, keep: Array
) -> CachePass:
    """``c`` frames through the aggregator's and the heads' caches, in stream order.

    ``frames [c, B, H, W, 3]``, ``patches [B, c, P, C]`` (their DINO tokens); ``keep`` bool ``[c]``:
    which frames the caches take in (the others attend but are not stored).
    """
    c, b, h, w, _ = frames.shape
    n = config.tokens_per_frame((h, w))
    stored = keep.astype(jnp.int32)
    index = state.frame + jnp.cumsum(stored) - stored  # each frame's place in the stream
    tokens = add_special_tokens(params["aggregator"], patches, first_frame=index == 0)
    ids = None
    if state.global_kv[0].ids is not None:
        ids = jnp.broadcast_to((index[:, None] * n + jnp.arange(n, dtype=jnp.int32)).reshape(1, c * n), (b, c * n))
    global_kv = tuple(FrameChunk(x, keep) for x in kvcache.begin_frame(state.global_kv))
    layers = layers_needed(config, track=state.queries is not None)
    inter, global_kv = run_layers(
        params["aggregator"], tokens, config, (h, w), keep=layers, global_kv=global_kv, cache_ids=ids
    )
    cache_len, global_kv = global_kv[0].lengths, tuple(x.layer for x in global_kv)
    registrations = None  # (the global layers' policy then shares its budget: a chunk of one frame)
    if state.camera_kv is not None and state.camera_kv[0].spec.policy.follows_anchors:
        registrations = kvcache.anchor_registrations(global_kv)
    # what the recurrent heads read of each frame
    read = [config.aggregator.depth - 1]
    if state.queries is not None:
        read += list(config.track_head.feature_extractor.intermediate_layer_idx)

    def frame(carry, xs):
        camera_kv, queries = carry
        frame_f, inter_f, index_f, keep_f = xs
        new_kv, new_q, out, finite = _frame_heads(
            params,
            config,
            camera_kv,
            queries,
            frame_f,
            {i: x[:, None] for i, x in inter_f.items()},
            index_f,
            registrations,
        )
        carry = (_keep_family_if(keep_f, new_kv, camera_kv), _select(keep_f, new_q, queries))
        return carry, (out, finite)

    per_frame = {i: jnp.moveaxis(inter[i], 1, 0) for i in read}  # [c, B, N, 2C]
    xs = (frames, per_frame, index, keep)
    if c == 1:  # one frame: no loop to carry the camera caches through (XLA updates them in place)
        (camera_kv, queries), (out, finite) = frame((state.camera_kv, state.queries), jax.tree.map(lambda x: x[0], xs))
        out, finite = jax.tree.map(lambda v: v[None], (out, finite))
    else:
        (camera_kv, queries), (out, finite) = jax.lax.scan(frame, (state.camera_kv, state.queries), xs)
    new_state = StreamState(state.frame + jnp.sum(stored), global_kv, camera_kv, queries, state.frame_hw)
    return CachePass(new_state, out, inter, finite, cache_len)


def _retry_until_finite(attempt, args: tuple, keep: Array) -> tuple[CachePass, Array]:
    """The retry loop of :func:`_store_finite_frames` (a ``while_loop``: not reverse-differentiable)."""
    state = args[1]

    def again(carry):
        keep, result, tried = carry
        return ~tried | jnp.any(keep & ~result.tokens_finite)

    def attempt_once(carry):
        keep, result, _ = carry
        bad = keep & ~result.tokens_finite
        keep = keep & ~(bad & (jnp.cumsum(bad) == 1))  # no frame dropped on the first try
        # ``state`` again, as a skipped frame restores it: an unbounded cache keeps the tried
        # buffers with the old lengths (a try only wrote past them), so they are not held twice
        start = (args[0], _keep_if(jnp.zeros((), bool), result.state, state), *args[2:])
        return keep, attempt(*start, keep), jnp.ones((), bool)

    def zeros(tree):
        return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), tree)

    shapes = jax.eval_shape(attempt, *args, keep)
    none_yet = CachePass(state, zeros(shapes.out), zeros(shapes.inter), jnp.ones_like(keep), zeros(shapes.cache_len))
    keep, result, _ = jax.lax.while_loop(again, attempt_once, (keep, none_yet, jnp.zeros((), bool)))
    return result, keep


def _store_finite_frames(attempt, args: tuple, keep: Array) -> tuple[CachePass, Array]:
    """Takes a chunk through the caches, leaving out every frame whose tokens turn non-finite.

    ``attempt(params, state, frames, patches, keep)`` is :func:`_through_caches` on the chunk
    (``args`` its first four arguments). Frame ``i`` of a chunk attends over the frames before
    it in the same call, so a frame found non-finite afterwards has already reached the later
    ones: the chunk is tried again from ``state`` without the first such frame until every
    stored frame is finite (one try when all are, at most ``c + 1``). Differentiable: the
    derivative is that of one try with the frames the loop kept (the choice itself is
    discrete). Returns ``(attempt's result, the frames stored)``.
    """

    @jax.custom_jvp
    def run(args, keep):
        return _retry_until_finite(attempt, args, keep)

    @run.defjvp
    def run_jvp(primals, tangents):
        args, keep = primals
        _, stored = _retry_until_finite(attempt, jax.lax.stop_gradient(args), keep)
        result, result_dot = jax.jvp(lambda a: attempt(*a, stored), (args,), (tangents[0],))
        return (result, stored), (result_dot, np.zeros(stored.shape, jax.dtypes.float0))

    return run(args, keep)


def _cached_chunk(
    params, state: StreamState, frames: Array, patches: Array, config: ModelConfig, skip_nonfinite: bool, present: Array
) -> CachePass:
    """The part of a chunk that reads and writes the caches: everything but the DINO patch
    embedding (``patches [B, c, P, C]`` of ``frames [c, B, H, W, 3]``, given) and the dense heads.

    ``present``: bool ``[c]``, False for padding frames. With ``skip_nonfinite`` a frame with a
    non-finite pixel, or whose tokens turn non-finite, is not stored either. Returns the pass,
    whose ``out`` holds ``frame_valid`` and ``cache_len`` (``[c]``) too, and bool ``[c]`` the
    frames the caches took in.
    """
    c = frames.shape[0]
    pixels_finite = jnp.all(jnp.isfinite(frames), axis=tuple(range(1, frames.ndim)))  # [c]

    def attempt(params, state, frames, patches, keep):
        return _through_caches(params, state, frames, patches, config, keep)

    if _one_try(c):
        passed = attempt(params, state, frames, patches, jnp.ones((c,), bool))
        valid = present & pixels_finite & passed.tokens_finite
        keep = valid if skip_nonfinite else present
        new_state = _keep_if(keep[0], passed.state, state)
        passed = passed._replace(state=new_state, cache_len=kvcache.cache_length(new_state.global_kv)[None])
    elif skip_nonfinite:
        passed, valid = _store_finite_frames(attempt, (params, state, frames, patches), present & pixels_finite)
        keep = valid
    else:
        passed = attempt(params, state, frames, patches, present)
        valid, keep = present & pixels_finite & passed.tokens_finite, present
    return passed._replace(out={**passed.out, "frame_valid": valid, "cache_len": passed.cache_len}), keep


def _frames_held(state: StreamState, config: ModelConfig) -> Optional[int]:
    """The frames a stream's caches can take in (a family that holds every call: ``unbounded``,
    or sized by ``max_frames``, see :func:`init_state`), or None when they never run out."""
    held = []
    families = ((state.global_kv, 1), (state.camera_kv, config.camera_head and config.camera_head.num_iterations))
    for kv, calls_per_frame in families:
        if kv is not None and kv[0].spec.holds_every_call:
            held.append(kv[0].store // (kv[0].spec.n * calls_per_frame))
    return min(held) if held else None


def _overflowed(state: StreamState, stored: Array, config: ModelConfig) -> Optional[Array]:
    """Per frame of a chunk (bool ``[c]``), whether it ran out of room in a cache that holds every
    call (:func:`_frames_held`), which would silently overwrite itself (its outputs are poisoned
    instead); None when the caches never run out. ``stored`` bool ``[c]``: the frames the caches
    took in; ``state``: the stream before the chunk."""
    held = _frames_held(state, config)
    if held is None:
        return None
    stored = stored.astype(jnp.int32)
    return state.frame + jnp.cumsum(stored) - stored >= held


def _poisoned(overflow: Array, out: dict) -> dict:
    """``out`` with its float arrays NaN where ``overflow`` (bool ``[]``, or one per leading
    index; None: ``out`` as it is)."""
    if overflow is None:
        return dict(out)

    def poison(v):
        if not jnp.issubdtype(v.dtype, jnp.floating):
            return v
        flag = jnp.reshape(overflow, jnp.shape(overflow) + (1,) * (v.ndim - jnp.ndim(overflow)))
        return jnp.where(flag, jnp.nan, v)

    return {k: poison(v) for k, v in out.items()}


# ------------------------------------------------------------------------------ programs
#: Outputs with one value per frame for the whole batch (no batch axis).
PER_FRAME_KEYS = ("cache_len", "frame_valid")


def _batch_first(out: dict) -> dict:
    """``{name: [frames, B, ...]}`` -> ``[B, frames, ...]`` (the per-frame keys as they are)."""
    return {k: (v if k in PER_FRAME_KEYS else jnp.moveaxis(v, 0, 1)) for k, v in out.items()}


@functools.partial(jax.jit, static_argnames=("config", "skip_nonfinite"), donate_argnames=("state",))
def _chunk_jit(params, state, frames, present, config, skip_nonfinite):
    """The program of :func:`stream_step` and :func:`stream_chunk`: ``frames [B, c, H, W, 3]``
    (batch first, as the mesh splits it) -> ``(state, out {name: [B, c, ...]})``."""
    new_state, out = chunk_step(
        params, state, jnp.moveaxis(frames, 1, 0), config, skip_nonfinite=skip_nonfinite, present=present
    )
    return sharding.constrain_state(new_state), _batch_first(out)


@functools.partial(jax.jit, static_argnames=("config", "cache", "return_state", "skip_nonfinite", "chunk"))
def _scan_jit(params, video, query_points, config, cache, return_state, skip_nonfinite, chunk):
    """The program of :func:`stream_scan`."""
    return scan_frames(params, video, query_points, config, cache, return_state, skip_nonfinite, chunk)


#: How a mesh places each kind of argument of a streaming program.
_PLACEMENTS = {
    "params": sharding.shard_params,
    "state": sharding.shard_state,
    "batch": sharding.shard_batch,
    "as_is": lambda x, mesh: x,
}


@dataclasses.dataclass(frozen=True)
class _Program:
    """A jitted streaming program as every entry point calls it: ``places`` says how a mesh
    places each array argument (a key of :data:`_PLACEMENTS`), ``static`` are its static
    arguments, ``mesh`` the mesh (None: one device)."""

    jitted: Any
    places: tuple
    static: tuple
    mesh: Any = None

    def _placed(self, args: tuple) -> tuple:
        return tuple(_PLACEMENTS[place](x, self.mesh) for place, x in zip(self.places, args))

    def __call__(self, *args, compiled=None):
        """The program on ``args``, placed on the mesh: jit-compiled for their signature, or
        ``compiled`` (from :meth:`compile`)."""
        with sharding.use(self.mesh):
            placed = self._placed(args)
            return self.jitted(*placed, *self.static) if compiled is None else compiled(*placed)

    def compile(self, *args):
        """The program compiled for the signature of ``args`` (their values unused), from
        :data:`_COMPILED` when it holds it."""

        def lower():
            with sharding.use(self.mesh):
                return self.jitted.lower(*self._placed(args), *self.static)

        return _kept((self.jitted, self.static, self.mesh, _signature(args)), lower)


def _kept(key, lower):
    """The program of ``key`` from :data:`_COMPILED`, else ``lower().compile()``, kept there."""
    compiled = _COMPILED.pop(key, None)
    if compiled is None:
        compiled = lower().compile()
    _COMPILED[key] = compiled  # most recent last
    while len(_COMPILED) > _COMPILED_KEEP:
        _COMPILED.pop(next(iter(_COMPILED)))
    return compiled


#: The programs of the last few :func:`compile_step` / :func:`compile_chunk` / :func:`compile_scan` signatures,
#: so a process that starts several streams of one shape compiles once (as ``jit`` would); kept apart from
#: JAX's own caches, which ``jax.clear_caches()`` empties.
_COMPILED: dict = {}
_COMPILED_KEEP = 4


def _signature(tree) -> tuple:
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves)


def compiled_programs() -> int:
    """How many streaming programs this process holds compiled: one for each input signature
    (shapes, dtypes, placement) and setting :func:`stream_step` / :func:`stream_chunk` (one
    program for both) and :func:`stream_scan` were called with, plus those kept by
    :func:`compile_step`, :func:`compile_chunk` and :func:`compile_scan`."""
    return _chunk_jit._cache_size() + _scan_jit._cache_size() + len(_COMPILED)


def clear_programs() -> None:
    """Drops every program :func:`compiled_programs` counts: the next call of an entry point
    traces and compiles again (a :class:`CompiledStep` or :class:`CompiledScan` already made
    keeps its own)."""
    _chunk_jit.clear_cache()
    _scan_jit.clear_cache()
    _COMPILED.clear()


# The kept programs go at exit before JAX's own handler (registered when jax was imported, so run
# after this one) drops its backends: left to the interpreter's teardown, the executables would be
# destroyed in the middle of the shutdown, after the backend that made them was let go.
atexit.register(clear_programs)


def _chunk_program(config: ModelConfig, skip_nonfinite: bool, mesh) -> _Program:
    return _Program(_chunk_jit, ("params", "state", "batch", "as_is"), (config, skip_nonfinite), mesh)


# ------------------------------------------------------------------------------ frames and chunks
def _frames_in(
    state: StreamState, frames, present, config: ModelConfig, cache: Optional[CacheConfig], one_frame: bool
) -> tuple[Array, Array, bool]:
    """``(frames [B, c, H, W, 3], present bool [c], batched)`` after the checks of a call: one frame
    (``[B, H, W, 3]`` / ``[H, W, 3]``, ``c = 1``) or a chunk (``[B, c, H, W, 3]`` / ``[c, H, W, 3]``)."""
    name = "frame" if one_frame else "frames"
    info = image_utils.validate_video(frames, patch_size=config.patch_size, single_frame=one_frame, name=name)
    frames = jnp.asarray(frames).reshape(info.shape)
    b, c, h, w, _ = info.shape
    _check_frame(state, jax.ShapeDtypeStruct((b, h, w, 3), frames.dtype), cache)  # shapes only: no slice
    if present is None:
        present = np.ones((c,), bool)
    if not hasattr(present, "shape") or tuple(present.shape) != (c,) or present.dtype != np.bool_:
        raise ValueError(
            f"present must be a bool array of shape ({c},) (one flag a frame), got "
            f"{getattr(present, 'dtype', type(present).__name__)} {tuple(getattr(present, 'shape', ()))}"
        )
    return frames, jnp.asarray(present), info.batched


def _frames_out(out: dict, batched: bool, one_frame: bool) -> dict:
    """The program's ``{name: [B, c, ...]}`` as the caller gets them: one frame without the frame
    axis (``[B, ...]``, whether or not it came with a batch axis), a chunk given without a batch
    axis without it."""
    if one_frame:
        return {
            k: (v.reshape(()) if k in PER_FRAME_KEYS else v.reshape(v.shape[:1] + v.shape[2:])) for k, v in out.items()
        }
    return out if batched else _unbatched(out)


def _unbatched(out: dict) -> dict:
    """Outputs of a B = 1 input given without its batch axis, without it."""
    return {k: (v if k in PER_FRAME_KEYS else v[0]) for k, v in out.items()}


def _run_chunk(
    program: _Program,
    params: dict,
    state: StreamState,
    frames,
    present,
    config: ModelConfig,
    cache: Optional[CacheConfig],
    one_frame: bool,
    compiled=None,
) -> tuple[StreamState, dict]:
    """:func:`stream_step` (``one_frame``) or :func:`stream_chunk`: the checks, ``program`` (or
    ``compiled``), the outputs' shape."""
    frames, present, batched = _frames_in(state, frames, present, config, cache, one_frame)
    state, out = program(params, state, frames, present, compiled=compiled)
    return state, _frames_out(out, batched, one_frame)


def _check_frame(state: StreamState, frame, cache: Optional[CacheConfig]) -> None:
    hw = tuple(state.frame_hw)
    if tuple(frame.shape[1:3]) != hw:
        raise ValueError(
            f"frame size changed inside a stream: the stream was started for {hw} (H, W), "
            f"got a frame of {tuple(frame.shape[1:3])}; start a new stream with init_state"
        )
    if frame.shape[0] != state.batch:
        raise ValueError(f"the stream was started with batch {state.batch}, got a frame batch of {frame.shape[0]}")
    if cache is not None and (
        cache.selector.for_family(len(state.global_kv)) != state.global_kv[0].spec.policy.without_frames()
    ):
        raise ValueError(
            f"cache {cache} is not the one this stream was started with "
            f"({state.global_kv[0].spec.policy}); start a new stream with init_state"
        )


def stream_step(
    params: dict,
    state: StreamState,
    frame,
    *,
    config: ModelConfig = ModelConfig(),
    cache: Optional[CacheConfig] = None,
    skip_nonfinite: bool = True,
    mesh=None,
) -> tuple[StreamState, dict]:
    """Streams one frame: a chunk of one (the program of :func:`stream_chunk` with one frame).

    The cache settings travel in ``state`` (from :func:`init_state`); ``cache``, if given, must
    be the one the state was made with. The state passed in is *donated*: its buffers are
    reused for the returned state (the caches are updated in place), so use only the returned
    state afterwards.

    Args:
      params: model params.
      state: from :func:`init_state` or the previous step.
      frame: ``[B, H, W, 3]`` (or ``[H, W, 3]`` for B = 1) float RGB in [0, 1].
      skip_nonfinite: a frame with a NaN/Inf pixel, or whose tokens turn non-finite, is not
        stored (the returned state equals ``state``) and is flagged ``frame_valid = False``;
        with False it is stored like any other frame (and poisons the cache).
      mesh: a ``("data", "model")`` mesh, best the one the state was made on
        (``init_state(..., mesh=)``): the state and the frame's batch are split as
        :mod:`xsv_jax.parallel.sharding` says, the params placed by :data:`xsv_jax.parallel.sharding.PARAM_RULES`.

    Returns:
      ``(state, out)``; ``out`` holds ``pose_enc [B, 9]``, ``depth [B, H, W, 1]``, ``depth_conf
      [B, H, W]``, ``world_points [B, H, W, 3]``, ``world_points_conf [B, H, W]``,
      ``cache_len []`` (valid global-cache tokens after this frame; the first global layer's
      under ``policy="infinite"``), ``frame_valid []`` bool and,
      when tracking, ``track [B, Q, 2]``, ``vis``, ``track_conf``. Under ``policy="unbounded"`` a
      frame past ``max_frames`` gives NaN outputs rather than overwriting the cache (also under a
      policy whose caches ``max_frames`` sized, see :func:`init_state`).
    """
    return _run_chunk(
        _chunk_program(config, skip_nonfinite, mesh), params, state, frame, None, config, cache, one_frame=True
    )


def stream_chunk(
    params: dict,
    state: StreamState,
    frames,
    *,
    present=None,
    config: ModelConfig = ModelConfig(),
    cache: Optional[CacheConfig] = None,
    skip_nonfinite: bool = True,
    mesh=None,
) -> tuple[StreamState, dict]:
    """Streams the next ``c`` frames of a stream in one call, as one chunk (the module doc's
    "A chunk"): what ``c`` :func:`stream_step` calls do.

    For a recorded video read piece by piece (``xsv-stream`` on a file). The outputs are those
    of ``c`` steps up to float rounding, as :func:`stream_scan` with ``chunk=c`` says; the state
    is *donated* as in :func:`stream_step`.

    Args:
      params, state, config, cache, skip_nonfinite, mesh: as for :func:`stream_step`
        (``skip_nonfinite``: a frame found non-finite after the chunk ran makes it run again
        without that frame).
      frames: ``[c, H, W, 3]`` (B = 1) or ``[B, c, H, W, 3]`` float RGB in [0, 1].
      present: bool ``[c]``, False for padding frames (e.g. to fill the last chunk of a video
        to the compiled size): they run but leave the state as they found it, come out with
        ``frame_valid`` False, and their outputs are to be dropped. None: every frame is
        present. Under ``policy="unbounded"`` padding frames need room in the cache too
        (``max_frames`` counts them).

    Returns:
      ``(state, out)``: the keys of :func:`stream_step`, each with a frame axis after the
      batch (``pose_enc [B, c, 9]``, ``depth [B, c, H, W, 1]``, ...; no batch axis for 4-D
      ``frames``), and ``cache_len [c]``, ``frame_valid [c]``.
    """
    return _run_chunk(
        _chunk_program(config, skip_nonfinite, mesh), params, state, frames, present, config, cache, one_frame=False
    )


class CompiledStep:
    """:func:`stream_step` or :func:`stream_chunk` compiled ahead of time for one stream's shapes
    (see :func:`compile_step`, :func:`compile_chunk`; ``CompiledChunk`` is this class).

    ``step(params, state, frames, present=None) -> (state, out)`` checks its input as the
    function it was compiled for does (one frame ``[B, H, W, 3]`` / ``[H, W, 3]`` from
    :func:`compile_step`; ``c`` frames from :func:`compile_chunk`, with any ``present`` mask) and
    runs the program it holds; ``state`` is donated. Params, state and frames must have the
    shapes, dtypes (and placement) it was compiled for, else a ``TypeError`` / ``ValueError``
    names the difference. ``compiled`` is the executable; the program lives as long as this
    object, so :func:`jax.clear_caches` (as in ``release_host_memory(clear_jax_caches=True)``)
    does not make it compile again.
    """

    def __init__(self, compiled, program: _Program, config: ModelConfig, cache: Optional[CacheConfig], one_frame: bool):
        self.compiled, self.program, self.one_frame = compiled, program, one_frame
        self.config, self.cache = config, cache

    def __call__(self, params: dict, state: StreamState, frames, present=None) -> tuple[StreamState, dict]:
        return _run_chunk(
            self.program,
            params,
            state,
            frames,
            present,
            self.config,
            self.cache,
            self.one_frame,
            compiled=self.compiled,
        )


#: :func:`compile_chunk`'s result: the class of :func:`compile_step`'s.
CompiledChunk = CompiledStep


def _compiled_chunk(params, state, frames, config, cache, skip_nonfinite, mesh, one_frame: bool) -> CompiledStep:
    """:func:`compile_step` (``one_frame``) / :func:`compile_chunk`."""
    if isinstance(frames, jax.ShapeDtypeStruct):
        shape = frames.shape[:1] + (1,) + frames.shape[1:] if one_frame else frames.shape
        frames, present = jax.ShapeDtypeStruct(shape, frames.dtype), jax.ShapeDtypeStruct(shape[1:2], jnp.bool_)
    else:
        frames, present, _ = _frames_in(state, frames, None, config, cache, one_frame)
    program = _chunk_program(config, skip_nonfinite, mesh)
    return CompiledStep(program.compile(params, state, frames, present), program, config, cache, one_frame)


def compile_step(
    params: dict,
    state: StreamState,
    frame,
    *,
    config: ModelConfig = ModelConfig(),
    cache: Optional[CacheConfig] = None,
    skip_nonfinite: bool = True,
    mesh=None,
) -> CompiledStep:
    """Compiles :func:`stream_step` for the shapes of ``(params, state, frame)`` without running it.

    Arguments as for :func:`stream_step`; their values are not used and ``state`` is not
    donated here, so without a mesh ``jax.ShapeDtypeStruct`` leaves (``jax.eval_shape``; the
    frame then ``[B, H, W, 3]``) will do. Returns a :class:`CompiledStep`, the program of
    :func:`compile_chunk` for one frame. Holding the program yourself lets a long-running
    process drop JAX's trace and compile caches after the compile (``xsv_jax.release_host_memory(
    clear_jax_caches=True)``) and keep streaming.
    The programs of the last four signatures are kept (not emptied by ``jax.clear_caches``),
    so a second stream of the same shapes does not compile again.
    """
    return _compiled_chunk(params, state, frame, config, cache, skip_nonfinite, mesh, one_frame=True)


def compile_chunk(
    params: dict,
    state: StreamState,
    frames,
    *,
    config: ModelConfig = ModelConfig(),
    cache: Optional[CacheConfig] = None,
    skip_nonfinite: bool = True,
    mesh=None,
) -> CompiledStep:
    """Compiles :func:`stream_chunk` for the shapes of ``(params, state, frames)`` (``c`` frames)
    without running it, as :func:`compile_step` does for :func:`stream_step` (a
    ``jax.ShapeDtypeStruct`` ``frames`` is ``[B, c, H, W, 3]``). Returns a :class:`CompiledStep`
    that takes ``c`` frames and any ``present`` mask without compiling again."""
    return _compiled_chunk(params, state, frames, config, cache, skip_nonfinite, mesh, one_frame=False)


# ------------------------------------------------------------------------------ whole videos
#: Frames whose frame-independent work :func:`stream_scan` runs as one batch by default.
SCAN_CHUNK = 4


def scan_frames(
    params,
    video,
    query_points,
    config: ModelConfig,
    cache: CacheConfig,
    return_state: bool = False,
    skip_nonfinite: bool = True,
    chunk: int = SCAN_CHUNK,
):
    """The pure streaming scan on prepared inputs (``video [B, S, H, W, 3]``, queries ``[B, Q, 2]``
    or None): ``(outputs with a leading frame axis after B, final state or None)``;
    :func:`stream_scan` validates, jit-compiles and calls it. Traceable and differentiable (a
    chunk run again without a non-finite frame has the derivative of its final run; under
    ``jax.grad``, ``skip_nonfinite=True`` costs one more forward pass of each chunk).

    A ``lax.scan`` of :func:`chunk_step` over chunks of ``chunk`` frames (:func:`chunk_frames`:
    one for a policy whose layers share one budget; never more than the video). The last chunk
    is padded by repeating the last frame; padding frames leave the state as it was and are
    dropped from the outputs.
    """
    b, s, h, w, _ = video.shape
    c = min(chunk_frames(cache.selector, chunk), s)
    chunks = -(-s // c)
    pad = chunks * c - s
    # sized by the whole stream: the padding frames too (written, then dropped): no overflow
    max_frames = chunks * c
    state = init_state(config, cache, image_hw=(h, w), batch=b, max_frames=max_frames)
    if query_points is not None:
        state = state.replace(queries=query_points)
    state = sharding.constrain_state(state)  # no-op without a mesh
    frames = jnp.moveaxis(video, 1, 0)  # [S, B, H, W, 3]
    if pad:
        frames = jnp.concatenate([frames, jnp.broadcast_to(frames[-1:], (pad, *frames.shape[1:]))])
    present = (jnp.arange(chunks * c) < s).reshape(chunks, c) if pad else None  # None: no padding frame

    def chunk_body(st, xs):
        frames_c, present_c = xs  # [c, B, H, W, 3], [c] or None
        st, out = chunk_step(params, st, frames_c, config, skip_nonfinite=skip_nonfinite, present=present_c)
        return sharding.constrain_state(st), out  # [c, ...] per output

    state, outs = jax.lax.scan(chunk_body, state, (frames.reshape(chunks, c, *frames.shape[1:]), present))
    outs = _batch_first({k: v.reshape(chunks * c, *v.shape[2:])[:s] for k, v in outs.items()})
    return (outs, state) if return_state else (outs, None)


def _scan_program(
    config: ModelConfig, cache: CacheConfig, return_state: bool, skip_nonfinite: bool, chunk, mesh
) -> _Program:
    return _Program(
        _scan_jit, ("params", "batch", "batch"), (config, cache, return_state, skip_nonfinite, check_chunk(chunk)), mesh
    )


def _run_scan(
    program: _Program,
    params: dict,
    video: Array,
    query_points: Optional[Array],
    batched: bool,
    return_state: bool,
    compiled=None,
):
    """:func:`stream_scan` on prepared inputs: ``program`` (or ``compiled``), the result's shape."""
    out, state = program(params, video, query_points, compiled=compiled)
    if not batched:
        out = _unbatched(out)
    return (out, state) if return_state else out


def stream_scan(
    params: dict,
    video,
    *,
    config: ModelConfig = ModelConfig(),
    cache: CacheConfig = CacheConfig(),
    query_points=None,
    return_state: bool = False,
    skip_nonfinite: bool = True,
    mesh=None,
    chunk: int = SCAN_CHUNK,
):
    """Streams a whole video through one ``lax.scan`` inside one ``jit``, ``chunk`` frames a step.

    The program is traced and compiled once for a given input shape and does not grow with
    the number of frames (the scan body is one chunk of frames).

    Args:
      params: model params.
      video: ``[S, H, W, 3]`` or ``[B, S, H, W, 3]`` float RGB in [0, 1], channels last.
      config: the model configuration.
      cache: how the KV cache is bounded and stored (``CacheConfig()``: XStreamVGGT pruning at
        2048 tokens with INT4 KCVT quantization; ``CacheConfig(policy="unbounded")`` is StreamVGGT).
      query_points: optional ``[Q, 2]`` / ``[B, Q, 2]`` pixels (x, y) to track.
      return_state: also return the final :class:`StreamState`.
      skip_nonfinite: see :func:`stream_step`.
      mesh: a ``("data", "model")`` mesh (:func:`xsv_jax.make_mesh`): the streams (batch) split over
        ``data``, heads, MLP units and the caches over ``model`` (:mod:`xsv_jax.parallel.sharding`).
      chunk: frames a chunk (the module doc's "A chunk"; one under a policy whose layers share
        one budget). The outputs are those of ``chunk=1`` up to float rounding; under an
        unquantized cache they agree to ~1e-6. Under a quantized cache a rounding difference
        can move a stored value across an INT4 rounding boundary, and the pruning selection
        after it can then differ: the outputs agree to the quantizer's own noise, not bit for
        bit. ``chunk=1`` is :func:`stream_step` frame after frame, bit for bit. A chunk holds
        its activations for ``chunk`` frames at a time (the dense heads' full-resolution
        feature maps, at large frames: lower it where memory is tight). Under
        ``policy="unbounded"`` the returned state's capacity is the video's length rounded up
        to whole chunks.

    Returns:
      A dict with ``pose_enc [..., S, 9]``, ``depth [..., S, H, W, 1]``, ``depth_conf [..., S, H, W]``,
      ``world_points [..., S, H, W, 3]``, ``world_points_conf [..., S, H, W]``, ``cache_len [S]``
      (valid global-cache tokens after each frame), ``frame_valid [S]`` and, with queries,
      ``track [..., S, Q, 2]``, ``vis``, ``track_conf`` (leading B only when given); plus the
      state if asked.
    """
    program = _scan_program(config, cache, return_state, skip_nonfinite, chunk, mesh)
    video, qp, batched = prepare_inputs(video, query_points, config)
    return _run_scan(program, params, video, qp, batched, return_state)


class CompiledScan:
    """:func:`stream_scan` compiled ahead of time for one video's shapes (see :func:`compile_scan`).

    ``scan(params, video, query_points=None)`` checks its inputs as :func:`stream_scan` does
    and returns what :func:`stream_scan` with the arguments given to :func:`compile_scan` returns
    (the outputs dict, plus the final state when compiled with ``return_state=True``), from the
    same program. The video must have the shape it was compiled for (``[S, H, W, 3]`` or
    ``[B, S, H, W, 3]``, ``B`` 1 for the former) and the queries ``[Q, 2]`` / ``[B, Q, 2]`` the same
    ``Q`` (or be None when compiled without), else a one-line ``ValueError`` says what it was
    compiled for. ``compiled`` is the executable (``compiled.as_text()``: its HLO); the program lives
    as long as this object, so :func:`jax.clear_caches` does not make it compile again.
    """

    def __init__(
        self,
        compiled,
        program: _Program,
        video_shape: tuple,
        queries_shape: Optional[tuple],
        config: ModelConfig,
        return_state: bool,
    ):
        self.compiled, self.program, self.config, self.return_state = compiled, program, config, return_state
        self.video_shape, self.queries_shape = video_shape, queries_shape

    def __call__(self, params: dict, video, query_points=None):
        video, qp, batched = prepare_inputs(video, query_points, self.config)
        got_q = None if qp is None else tuple(qp.shape)
        if tuple(video.shape) != self.video_shape or got_q != self.queries_shape:
            raise ValueError(
                f"this scan was compiled for a video of {self.video_shape} [B, S, H, W, 3] and queries "
                f"{self.queries_shape}, got {tuple(video.shape)} and {got_q}; "
                f"call compile_scan for these shapes"
            )
        return _run_scan(self.program, params, video, qp, batched, self.return_state, compiled=self.compiled)


def compile_scan(
    params: dict,
    video,
    *,
    config: ModelConfig = ModelConfig(),
    cache: CacheConfig = CacheConfig(),
    query_points=None,
    return_state: bool = False,
    skip_nonfinite: bool = True,
    chunk: int = SCAN_CHUNK,
    mesh=None,
) -> CompiledScan:
    """Compiles :func:`stream_scan` for the shapes of ``(params, video, query_points)`` without running it.

    Arguments as for :func:`stream_scan` (``video [S, H, W, 3]`` or ``[B, S, H, W, 3]``,
    ``query_points [Q, 2]`` / ``[B, Q, 2]`` or None); their values are not used. Returns a
    :class:`CompiledScan`, whose call runs the program on a video of that shape. The programs of the
    last four signatures of :func:`compile_step`, :func:`compile_chunk` and this function are kept
    (one store), so compiling the same shapes again does not compile again.
    """
    program = _scan_program(config, cache, return_state, skip_nonfinite, chunk, mesh)
    video, qp, _ = prepare_inputs(video, query_points, config)
    return CompiledScan(
        program.compile(params, video, qp),
        program,
        tuple(video.shape),
        None if qp is None else tuple(qp.shape),
        config,
        return_state,
    )


def cache_nbytes(state: StreamState) -> dict[str, int]:
    """Bytes held by the cache arrays of a stream state.

    ``"global"``: the aggregator's global-attention caches of every layer (codes, scales, zero
    points, group ids and the length; token ids too when ``record_ids``); ``"camera"``: the
    camera trunk caches; ``"total"``: both. Works on arrays and on ``jax.eval_shape`` output.
    """
    out = {
        "global": kvcache.tree_nbytes(state.global_kv),
        "camera": kvcache.tree_nbytes(state.camera_kv) if state.camera_kv is not None else 0,
    }
    out["total"] = out["global"] + out["camera"]
    return out


def cache_bytes_in_use(state: StreamState) -> dict[str, int]:
    """Bytes of the *valid* cache of a stream state: each family's allocation times length / slots.

    :func:`cache_nbytes` gives the fixed allocation (all slots); this is the memory a cache
    that grows as it fills would hold, e.g. StreamVGGT's concatenating cache.
    """
    out = {}
    for name, kv in (("global", state.global_kv), ("camera", state.camera_kv)):
        if kv is None:
            out[name] = 0
            continue
        slots = kv[0].store
        # the layers' mean valid length (each layer has its own under policy="infinite")
        used = sum(min(int(layer.length), slots) for layer in kv) / len(kv)
        out[name] = int(round(kvcache.tree_nbytes(kv) * used / slots))
    out["total"] = out["global"] + out["camera"]
    return out


def format_bytes(n: float) -> str:
    """``1536`` -> ``"1.5 KiB"``."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"


def memory_summary(state: StreamState) -> str:
    """A readable account of what a stream state holds."""
    fmt = format_bytes

    def kind(x):
        return str(x.dtype) if hasattr(x, "dtype") else type(x).__name__

    def describe(name, kv):
        if kv is None:
            return f"{name}: none"
        batch, heads, slots = formats.logical_shape(kv[0].k)[:3]
        nbytes = kvcache.tree_nbytes(kv)
        return (
            f"{name}: {len(kv)} layers x batch {batch} x {heads} heads x {slots} slots, "
            f"K {kind(kv[0].k)} / V {kind(kv[0].v)}: {fmt(nbytes)} "
            f"({nbytes / max(kvcache.kv_elements(kv), 1):.3f} B per stored K/V element)"
        )

    nb = cache_nbytes(state)
    h, w = state.frame_hw
    lines = [
        f"stream state for {h}x{w} frames:",
        "  " + describe("global", state.global_kv),
        "  " + describe("camera", state.camera_kv),
        f"  total {fmt(nb['total'])}",
    ]
    return "\n".join(lines)
