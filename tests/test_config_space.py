"""The configuration space a user can ask for, drawn (Hypothesis) and checked against oracles.

Each drawn example picks a *program* (model, frame size, batch, cache policy and format, track
queries on or off, ``skip_nonfinite``, frames per chunk; the static part, so that compiled
programs are shared between examples) and a *stream* (its length 1-24, the frames, NaN / Inf
frames at any position, frame 0 included). Oracles, with their bounds:

* ``stream_step`` frame by frame, ``stream_chunk`` (``c`` frames a call, the last call padded)
  and ``stream_scan`` (``chunk=c``) agree: the same ``frame_valid`` and ``cache_len`` exactly;
  outputs within 1e-5 relative for float caches (the chunk's GEMMs run over ``c`` frames at
  once, so XLA may round them differently), bit for bit at ``c = 1`` (the scan: unless its
  known length sized a float cache, which then attends in place, in another summation order);
* the cache length follows the policy's rule from the frames the stream kept: ``+N`` a stored
  frame, capped at the policy's store (no cap unbounded);
* with ``skip_nonfinite`` a bad frame (a NaN / Inf pixel, or a finite one whose tokens
  overflow) is flagged and every other frame's outputs equal those of
  the stream without the bad frames (bit for bit: the same program on the same values);
  without it the frames before the first bad one are untouched and the bad ones flagged;
* an unbounded float cache's depth, points and confidences equal ``forward(causal=True)`` within
  1e-5 relative (the same computation: fp32 on CPU), and its poses equal an independent
  re-statement of the camera head's streaming recurrence (one trunk pass per token over the
  inputs of every earlier token, plain attention, no cache) within 1e-5; batch poses differ by
  design (SPEC §3.3: the batch trunk attends per iteration);
* a setting the validator refuses raises one line naming the setting before anything compiles.

30 drawn streams in the default tier (with test_cache_oracle.py's 30 drawn caches, 60 drawn
configurations), 150 over more programs in the slow tier (with the caches' 150: 300).

The policies' kept ids against a NumPy re-statement of each rule, over every range of the
blockwise attention, are ``tests/test_cache_oracle.py``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import xsv_jax
from conftest import rel_err
from xsv_jax.model.heads.camera import CameraParts, activate_pose, trunk_block
from xsv_jax.model.layers import layer_names

FLOAT_KEYS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")
DENSE_KEYS = ("depth", "depth_conf", "world_points", "world_points_conf")


@dataclasses.dataclass(frozen=True)
class Program:
    """The static part of a drawn configuration."""

    name: str
    hw: tuple[int, int]
    batch: int
    cache: xsv_jax.CacheConfig
    chunk: int
    scan_frames: int
    queries: bool = False
    skip_nonfinite: bool = True


def _cache(policy, **kw):
    return xsv_jax.CacheConfig(policy=policy, record_ids=True, **kw)


#: The default tier's programs: every policy family, a float and a packed cache, batch 1-3,
#: track queries on and off, one patch row up to 6 x 8 patches, chunk 1-5, both NaN modes.
PROGRAMS = (
    # 53 tokens a frame: the scan's unbounded buffer is 12 frames = 636 slots (two blocks to a
    # span: the README's crash), the steps' 24 frames = 1 272 (spans plus a rest)
    # (its scan is the README's own line, so test_readme_unbounded_scan_... shares its program)
    Program("unbounded_float", (84, 112), 1, xsv_jax.CacheConfig(policy="unbounded"), chunk=4, scan_frames=9),
    Program(
        "xstream_int4_b2",
        (42, 28),
        2,
        _cache("xstream", max_tokens=40, pool_size=4),
        chunk=3,
        scan_frames=7,
        skip_nonfinite=False,
    ),
    Program(
        "window_b3_one_row", (14, 42), 3, _cache("sliding_window", max_tokens=20), chunk=1, scan_frames=11, queries=True
    ),
)
#: More programs for the slow tier.
SLOW_PROGRAMS = PROGRAMS + (
    Program(
        "sink_int2_ktvt",
        (28, 42),
        1,
        _cache("sink_window", max_tokens=30, quant="KTVT", bits=2),
        chunk=2,
        scan_frames=6,
        queries=True,
    ),
    Program(
        "xstream_float_c1",
        (56, 84),
        1,
        _cache("xstream", max_tokens=300, quant=None, pool_size=16),
        chunk=1,
        scan_frames=12,
    ),
    Program("unbounded_kcvt_b2", (28, 28), 2, _cache("unbounded", quant="KCVT"), chunk=2, scan_frames=5),
    Program("xstream_ktvc_big", (84, 112), 1, _cache("xstream", max_tokens=700, quant="KTVC"), chunk=5, scan_frames=16),
)
MAX_FRAMES = 24
#: A bad frame's one bad pixel: non-finite, or finite and so large that its tokens overflow
#: (found only after the frame ran: a chunk holding it runs again without it).
BAD_VALUES = (np.nan, np.inf, -np.inf, np.float32(3e38))


@functools.lru_cache(maxsize=1)
def micro_model():
    """(config, params): a 2-layer model of width 64 with a track head (1 aggregator head of 64, so
    its caches quantize; a 2-head camera trunk of 64 each, so those quantize too)."""
    config = xsv_jax.ModelConfig.tiny(width=64, depth=2, track_head=True)
    return config, xsv_jax.random_params(config, 3)


def _video(frames: int, program: Program, seed: int, bad: dict) -> np.ndarray:
    rng = np.random.default_rng(seed)
    h, w = program.hw
    base = rng.random((program.batch, 1, h, w, 3), dtype=np.float32)
    drift = np.linspace(0, 0.3, frames, dtype=np.float32)[None, :, None, None, None]
    video = np.clip(
        base
        + drift * rng.standard_normal((program.batch, frames, 1, 1, 3)).astype(np.float32)
        + 0.05 * rng.standard_normal((program.batch, frames, h, w, 3)).astype(np.float32),
        0,
        1,
    )
    for f, value in bad.items():
        video[:, f, (f * 7) % h, (f * 5) % w, f % 3] = value
    return video.astype(np.float32)


def _queries(program: Program) -> Optional[np.ndarray]:
    if not program.queries:
        return None
    h, w = program.hw
    return np.tile(np.asarray([[w * 0.25, h * 0.5], [w * 0.75, h * 0.25]], np.float32)[None], (program.batch, 1, 1))


def _init(config, program: Program):
    return xsv_jax.init_state(
        config,
        program.cache,
        image_hw=program.hw,
        batch=program.batch,
        max_frames=MAX_FRAMES if not program.cache.bounded else None,
        query_points=_queries(program),
    )


@functools.lru_cache(maxsize=None)
def _scan_attends_as_the_steps(program: Program) -> bool:
    """Whether ``stream_scan``'s caches attend as the steps' do. The scan knows its length, so a
    cache its budget never fills is sized by it (``holds_every_call``) and attends in place,
    where the steps' float cache of budget size attends in two parts: another summation order
    (1e-5 then, not bit for bit). A quantized cache attends over its work buffer either way."""
    config, _ = micro_model()
    c = min(program.chunk, program.scan_frames)

    def families(max_frames):
        state = jax.eval_shape(
            lambda: xsv_jax.init_state(
                config, program.cache, image_hw=program.hw, batch=program.batch, max_frames=max_frames
            )
        )
        return [(kv[0].spec.holds_every_call, kv[0].spec.quantizer) for kv in (state.global_kv, state.camera_kv)]

    steps = families(MAX_FRAMES if not program.cache.bounded else None)
    scan = families(-(-program.scan_frames // c) * c)
    return all(a[0] == b[0] or a[1] is not None for a, b in zip(steps, scan))


def _by_steps(params, config, program: Program, video: np.ndarray) -> dict:
    state = _init(config, program)
    outs = []
    for f in range(video.shape[1]):
        state, out = xsv_jax.stream_step(
            params, state, video[:, f], config=config, cache=program.cache, skip_nonfinite=program.skip_nonfinite
        )
        outs.append(jax.tree.map(np.asarray, out))
    return {k: np.stack([o[k] for o in outs], axis=0 if k in ("cache_len", "frame_valid") else 1) for k in outs[0]}


def _by_chunks(params, config, program: Program, video: np.ndarray) -> dict:
    state = _init(config, program)
    c, s = program.chunk, video.shape[1]
    parts = []
    for start in range(0, s, c):
        piece = video[:, start : start + c]
        real = piece.shape[1]
        present = np.arange(c) < real
        piece = np.concatenate([piece, np.repeat(piece[:, -1:], c - real, 1)], 1)
        state, out = xsv_jax.stream_chunk(
            params,
            state,
            piece,
            present=present,
            config=config,
            cache=program.cache,
            skip_nonfinite=program.skip_nonfinite,
        )
        parts.append({k: _take_frames(k, np.asarray(v), real) for k, v in out.items()})
    return {
        k: np.concatenate([p[k] for p in parts], axis=0 if k in ("cache_len", "frame_valid") else 1) for k in parts[0]
    }


def _take_frames(key: str, v: np.ndarray, real: int) -> np.ndarray:
    return v[:real] if key in ("cache_len", "frame_valid") else v[:, :real]


def _expected_cache_len(program: Program, n: int, stored: np.ndarray) -> np.ndarray:
    cache = program.cache
    store = None
    if cache.bounded:
        store = cache.max_tokens if cache.policy == "sliding_window" else max(cache.max_tokens, 2 * n)
    length, out = 0, []
    for keep in stored:
        if keep:
            length = length + n if store is None else min(length + n, store)
        out.append(length)
    return np.asarray(out)


def _assert_close(ours: dict, ref: dict, keys, bound: float, where: str, exact: bool = False) -> None:
    for k in keys:
        if k not in ref or np.size(ref[k]) == 0:  # (no frame left to compare)
            continue
        if exact:
            np.testing.assert_array_equal(ours[k], ref[k], err_msg=f"{where}: {k}")
        else:
            err = rel_err(ours[k], ref[k])
            assert err <= bound, f"{where}: {k} differs by {err:.2e} relative (bound {bound:.0e})"


@functools.partial(jax.jit, static_argnames=("cfg",))
def _recurrence_token(params: dict, history, count, tok, embedded, cfg):
    """One iteration of one frame of :func:`camera_recurrence`: ``history [depth, B, slots, C]``
    holds the trunk inputs of every earlier token; this one is slot ``count``. (One program per
    config and stream length, shared by every drawn stream of a program.)"""
    parts = CameraParts(cfg)
    names = layer_names("trunk", cfg.trunk_depth)
    variables = {"params": {k: v for k, v in params.items() if k not in names}}
    block = trunk_block(cfg)
    x = parts.apply(variables, tok, embedded, method=CameraParts.modulate)  # [B, 1, C]
    seen = jnp.arange(history.shape[2]) <= count
    for layer, name in enumerate(names):
        history = history.at[layer, :, count].set(x[:, 0])
        y, _ = block.apply({"params": params[name]}, history[layer], None, seen[None, None, None, :])
        x = y[:, count][:, None]
    return history, parts.apply(variables, x, method=CameraParts.predict)


def camera_recurrence(params: dict, cfg, camera_tokens: np.ndarray) -> np.ndarray:
    """The camera head's streaming recurrence re-stated without a cache.

    ``camera_tokens [B, S, C]`` (the last aggregator layer's camera tokens). Iteration ``i`` of
    frame ``f`` is one token of a growing sequence; each trunk block runs on *all* the inputs it
    has seen so far (plain attention over them, no cache; the history is held in a buffer of
    every token of the stream, the slots not yet seen masked out) and the token's output is its
    own row. Returns the last iteration's pose ``[B, S, 9]``."""
    b, s, c = camera_tokens.shape
    parts = CameraParts(cfg)
    names = layer_names("trunk", cfg.trunk_depth)
    variables = {"params": {k: v for k, v in params.items() if k not in names}}
    history = jnp.zeros((cfg.trunk_depth, b, s * cfg.num_iterations, c), jnp.float32)
    poses, count = [], 0
    for f in range(s):
        tok = parts.apply(variables, jnp.asarray(camera_tokens[:, f : f + 1]), method=CameraParts.normalize)
        embedded = parts.apply(variables, tok, method=CameraParts.empty_pose)
        pred = jnp.zeros_like(embedded)
        for _ in range(cfg.num_iterations):
            history, delta = _recurrence_token(params, history, count, tok, embedded, cfg=cfg)
            pred = pred + delta
            embedded = pred
            count += 1
        poses.append(np.asarray(activate_pose(pred, cfg))[:, 0])
    return np.stack(poses, axis=1)


@st.composite
def streams(draw, programs):
    program = draw(st.sampled_from(programs))
    frames = draw(st.integers(1, MAX_FRAMES))
    total = max(frames, program.scan_frames)
    bad = draw(st.dictionaries(st.integers(0, total - 1), st.sampled_from(BAD_VALUES), max_size=2))
    return program, frames, bad, draw(st.integers(0, 2**31 - 1))


def check_stream(program: Program, frames: int, bad: dict, seed: int) -> None:
    config, params = micro_model()
    n = config.tokens_per_frame(program.hw)
    total = max(frames, program.scan_frames)
    video = _video(total, program, seed, bad)
    where = f"{program.name}, {total} frames, bad {sorted(bad)}"
    steps = _by_steps(params, config, program, video)
    is_bad = np.isin(np.arange(total), list(bad))
    first_bad = int(np.argmax(is_bad)) if is_bad.any() else total
    if program.skip_nonfinite:
        np.testing.assert_array_equal(steps["frame_valid"], ~is_bad, err_msg=where)
    else:  # stored, a bad frame poisons every later one
        assert steps["frame_valid"][:first_bad].all() and not steps["frame_valid"][is_bad].any(), where
    stored = ~is_bad if program.skip_nonfinite else np.ones(total, bool)
    np.testing.assert_array_equal(steps["cache_len"], _expected_cache_len(program, n, stored), err_msg=where)

    # a stream_step loop against stream_chunk at c frames a call and stream_scan(chunk=c)
    quantized = program.cache.quantizes(config.aggregator.head_dim)
    agree = dict(bound=1e-5, exact=program.chunk == 1)
    clean = ~is_bad  # a bad frame's own outputs are not defined
    upto = total if program.skip_nonfinite else first_bad  # a stored NaN frame poisons what follows
    chunks = _by_chunks(params, config, program, video[:, :frames])
    np.testing.assert_array_equal(chunks["frame_valid"], steps["frame_valid"][:frames], err_msg=where)
    np.testing.assert_array_equal(chunks["cache_len"], steps["cache_len"][:frames], err_msg=where)
    if not quantized or program.chunk == 1:
        ok = slice(0, min(upto, frames))
        _assert_close(
            {k: v[:, ok][:, clean[ok]] for k, v in chunks.items() if k in FLOAT_KEYS},
            {k: v[:, ok][:, clean[ok]] for k, v in steps.items() if k in FLOAT_KEYS},
            FLOAT_KEYS,
            where=where + " (stream_chunk vs stream_step)",
            **agree,
        )
    scan = xsv_jax.stream_scan(
        params,
        video[:, : program.scan_frames],
        config=config,
        cache=program.cache,
        query_points=_queries(program),
        skip_nonfinite=program.skip_nonfinite,
        chunk=program.chunk,
    )
    scan = jax.tree.map(np.asarray, scan)
    s = program.scan_frames
    np.testing.assert_array_equal(scan["frame_valid"], steps["frame_valid"][:s], err_msg=where)
    if program.cache.bounded:  # unbounded: the scan's capacity is its own length (cache_len alike)
        np.testing.assert_array_equal(scan["cache_len"], steps["cache_len"][:s], err_msg=where)
    if not quantized or program.chunk == 1:
        ok = slice(0, min(upto, s))
        _assert_close(
            {k: scan[k][:, ok][:, clean[ok]] for k in FLOAT_KEYS},
            {k: steps[k][:, ok][:, clean[ok]] for k in FLOAT_KEYS},
            FLOAT_KEYS,
            where=where + " (stream_scan vs stream_step)",
            bound=agree["bound"],
            exact=agree["exact"] and _scan_attends_as_the_steps(program),
        )

    if bad and program.skip_nonfinite:  # a skipped frame leaves the stream as if it never came
        good = video[:, ~is_bad]
        if good.shape[1]:
            ref = _by_steps(params, config, program, good)
            _assert_close(
                {k: v[:, ~is_bad] for k, v in steps.items() if k in FLOAT_KEYS},
                ref,
                FLOAT_KEYS,
                bound=0,
                where=where + " (skipped frames)",
                exact=True,
            )

    if not program.cache.bounded and not quantized and not bad:
        batch = xsv_jax.forward(
            params, video[:, :s], config=config, causal=True, return_intermediates=True, query_points=_queries(program)
        )
        batch = jax.tree.map(np.asarray, batch)
        _assert_close(
            {k: steps[k][:, :s] for k in DENSE_KEYS},
            batch,
            DENSE_KEYS,
            bound=1e-5,
            where=where + " (unbounded stream vs forward(causal=True))",
        )
        camera_tokens = batch["intermediates"][-1][:, :, 0]
        poses = camera_recurrence(params["camera_head"], config.camera_head, camera_tokens)
        _assert_close(
            {"pose_enc": steps["pose_enc"][:, :s]},
            {"pose_enc": poses},
            ["pose_enc"],
            bound=1e-5,
            where=where + " (stream poses vs the re-stated recurrence)",
        )


# no shrinking: an example costs seconds, and the failure message names the program and frames
_SETTINGS = dict(
    derandomize=True,
    deadline=None,
    database=None,
    print_blob=True,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


#: Drawn streams in the default tier; with the 30 drawn caches of test_cache_oracle.py, 60
#: drawn configurations (and 300 drawn settings of the validator below).
DEFAULT_EXAMPLES = 30


@settings(max_examples=int(os.environ.get("XSV_CONFIG_SPACE_EXAMPLES", DEFAULT_EXAMPLES)), **_SETTINGS)
@given(streams(PROGRAMS))
def test_drawn_streams_agree_with_their_oracles(drawn):
    check_stream(*drawn)


@pytest.mark.slow
@settings(max_examples=150, **_SETTINGS)
@given(streams(SLOW_PROGRAMS))
def test_drawn_streams_agree_with_their_oracles_many(drawn):
    check_stream(*drawn)


def test_readme_unbounded_scan_on_nine_frames_of_84x112():
    """Regression: the README's ``CacheConfig(policy="unbounded")`` line on ``ModelConfig.tiny()``-
    sized frames raised ``TypeError: slice slice_sizes must be less than or equal to operand
    shape`` (9 frames x 53 tokens, in chunks of 4: a 636-slot buffer)."""
    config, params = micro_model()
    video = _video(9, PROGRAMS[0], 0, {})[0]
    out = xsv_jax.stream_scan(params, video, config=config, cache=xsv_jax.CacheConfig(policy="unbounded"))
    assert out["depth"].shape == (9, 84, 112, 1)
    assert np.all(np.isfinite(np.asarray(out["depth"])))
    np.testing.assert_array_equal(np.asarray(out["cache_len"]), 53 * np.arange(1, 10))


@pytest.mark.parametrize("program", [PROGRAMS[2], PROGRAMS[0]], ids=lambda p: f"chunk{p.chunk}")
@pytest.mark.parametrize(
    "bad",
    [{0: np.nan}, {2: np.inf}, {1: np.nan, 4: -np.inf}, {1: np.float32(3e38)}],
    ids=["frame0", "frame2", "two", "overflow_inside_a_chunk"],
)
def test_a_bad_frame_is_left_out_on_every_path(program, bad):
    """``stream_step``, ``stream_chunk`` and ``stream_scan`` at one frame a call and at four: a
    NaN / Inf frame (the first one included), or one whose finite pixel overflows its tokens
    (found after its chunk ran), is flagged and not stored, and every other frame's
    outputs are those of the stream without it (``check_stream``'s oracles)."""
    assert program.skip_nonfinite
    check_stream(program, 6, bad, seed=11)


# ------------------------------------------------------------------------------ the validator
SETTING_VALUES = dict(
    policy=["xstream", "sliding_window", "sink_window", "unbounded", "lru"],
    max_tokens=[0, 5, 11, 29, 100, 2048, -3],
    pool_size=[1, 16, 0],
    quant=[None, "auto", "KCVT", "KTVT", "KTVC", "KCVC", "K8V8"],
    bits=[2, 4, 3, 8],
    group_size=[64, 32, 48, 0],
    scale_dtype=["float32", "float16", "bfloat16", "float64"],
    hw=[(28, 42), (14, 14), (30, 42), (0, 28), (42, 13)],
    max_frames=[None, 4],
    chunk=[1, 4, 0, -2, 2.5, True],
)


def _refusal(s: dict, config) -> Optional[str]:
    """The setting a correct validator must refuse (None: it must accept), stated independently."""
    from xsv_jax.kvcache.policies import policy_names

    if s["policy"] not in policy_names():
        return "policy"
    if s["quant"] not in (None, "auto", "KCVT", "KTVT", "KTVC", "KCVC"):
        return "quant"
    if s["bits"] not in (2, 4):
        return "bits"
    if s["group_size"] <= 0:
        return "group_size"
    if s["max_tokens"] <= 0:
        return "max_tokens"
    if s["pool_size"] <= 0:
        return "pool_size"
    if s["scale_dtype"] not in ("float32", "float16", "bfloat16"):
        return "scale_dtype"
    h, w = s["hw"]
    p = config.patch_size
    if h <= 0 or w <= 0 or h % p or w % p:
        return "image_hw"
    n = config.tokens_per_frame((h, w))
    bounded = s["policy"] != "unbounded"
    if not bounded and s["max_frames"] is None:
        return "max_frames"
    if bounded and s["max_tokens"] < n:
        return "max_tokens"
    quant = s["quant"] if s["quant"] != "auto" else ("KCVT" if s["policy"] == "xstream" else None)
    per_token = quant is not None and "T" in quant  # K or V per token (KT.. or ..VT)
    if per_token and config.aggregator.head_dim % s["group_size"]:
        return "group_size"
    if isinstance(s["chunk"], bool) or not isinstance(s["chunk"], int) or s["chunk"] < 1:
        return "chunk"
    return None


@settings(max_examples=300, **_SETTINGS)
@given(st.fixed_dictionaries({k: st.sampled_from(v) for k, v in SETTING_VALUES.items()}))
def test_the_validator_accepts_what_runs_and_refuses_the_rest_in_one_line(s):
    """A setting the validator refuses raises ``ValueError`` up front, in one line naming it; one
    it accepts builds a stream state (traced: shapes only) without raising."""
    config = micro_model()[0]
    expected = _refusal(s, config)
    try:
        cache = xsv_jax.CacheConfig(
            policy=s["policy"],
            max_tokens=s["max_tokens"],
            pool_size=s["pool_size"],
            quant=s["quant"],
            bits=s["bits"],
            group_size=s["group_size"],
            scale_dtype=s["scale_dtype"],
        )
        jax.eval_shape(lambda: xsv_jax.init_state(config, cache, image_hw=s["hw"], max_frames=s["max_frames"]))
        xsv_jax.stream.check_chunk(s["chunk"])
    except ValueError as err:
        message = str(err)
        assert expected is not None, f"{s} refused: {message}"
        assert "\n" not in message, message
        named = {"image_hw": ("image_hw", "multiple", "patch"), "quant": ("quant",)}.get(expected, (expected,))
        assert any(word in message for word in named), f"{s}: {message!r} does not name {expected}"
    else:
        assert expected is None, f"{s} accepted, but {expected} is invalid"
