"""DPT head: parity with the reference depth / point heads, and unit tests of its pieces."""

from __future__ import annotations

import dataclasses
import math
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import load_npz, rel_err
from xsv_jax.loading.params import flatten, unflatten
from xsv_jax.model.config import DPTHeadConfig
from xsv_jax.model.heads import dpt
from xsv_jax.model.heads.dpt import DPTHead

TOL = 1e-5
HEAD_OUTPUTS = {"depth_head": ("depth", "depth_conf"), "point_head": ("world_points", "world_points_conf")}


def _random_params(head: DPTHead, *args, seed: int = 0, **kw) -> dict:
    """Random params of the right tree, without running (slow, op-by-op) init."""
    shapes = jax.eval_shape(lambda k: head.init(k, *args, **kw), jax.random.key(0))["params"]
    rng = np.random.default_rng(seed)
    flat = {}
    for path, s in flatten(shapes).items():
        fan_in = int(np.prod(s.shape[:-1])) if path[-1] == "kernel" else 1
        scale = fan_in**-0.5 if path[-1] == "kernel" else 0.05
        flat[path] = (rng.normal(0, scale, s.shape) + (path[-1] == "scale")).astype(np.float32)
    return unflatten(flat)


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def tiny(tiny_model):
    cfg, params, _, _ = tiny_model
    inter = load_npz("intermediates.npz")
    # [L, T, 2C] for frame 0 and the last frame -> per layer [B=1, S=2, T, 2C]
    stacked = np.stack([inter["agg_tokens_f0"], inter["agg_tokens_flast"]], axis=1)[:, None]
    tokens = [jnp.asarray(t) for t in stacked]
    ref = load_npz("streamvggt_stream.npz")
    image_hw = tuple(ref["depth"].shape[1:3])
    return dict(
        cfg=cfg,
        params=params,
        tokens=tokens,
        ref=ref,
        image_hw=image_hw,
        patch_start_idx=cfg.aggregator.patch_start_idx,
    )


@pytest.fixture(scope="module")
def head_outputs(tiny):
    """Depth and point head outputs on frames (0, last); one jit per head."""
    out = {}
    for name in HEAD_OUTPUTS:
        head = DPTHead(getattr(tiny["cfg"], name))
        fn = jax.jit(lambda p, t, head=head: head.apply({"params": p}, t, tiny["image_hw"], tiny["patch_start_idx"]))
        out[name] = jax.device_get(fn(tiny["params"][name], tiny["tokens"]))
    return out


# ----------------------------------------------------------------------------- parity


@pytest.mark.parametrize("name", list(HEAD_OUTPUTS))
def test_param_tree_matches_checkpoint(tiny, name):
    cfg = getattr(tiny["cfg"], name)
    shapes = jax.eval_shape(
        lambda k: DPTHead(cfg).init(k, tiny["tokens"], tiny["image_hw"], tiny["patch_start_idx"]), jax.random.key(0)
    )
    ours = {p: tuple(s.shape) for p, s in flatten(shapes["params"]).items()}
    ckpt = {p: tuple(np.shape(a)) for p, a in flatten(tiny["params"][name]).items()}
    assert ours == ckpt


def test_feature_extractor_param_tree_matches_checkpoint(tiny):
    cfg = tiny["cfg"].track_head.feature_extractor
    shapes = jax.eval_shape(
        lambda k: DPTHead(cfg).init(k, tiny["tokens"], tiny["image_hw"], tiny["patch_start_idx"]), jax.random.key(0)
    )
    ours = {p: tuple(s.shape) for p, s in flatten(shapes["params"]).items()}
    ckpt = {p: tuple(np.shape(a)) for p, a in flatten(tiny["params"]["track_head"]["feature_extractor"]).items()}
    assert ours == ckpt


@pytest.mark.parametrize("frame", [0, -1], ids=["f0", "flast"])
@pytest.mark.parametrize(
    "name,which", [(n, w) for n in HEAD_OUTPUTS for w in (0, 1)], ids=[k for n in HEAD_OUTPUTS for k in HEAD_OUTPUTS[n]]
)
def test_parity_with_reference(tiny, head_outputs, name, which, frame):
    key = HEAD_OUTPUTS[name][which]
    ours = head_outputs[name][which][0, 0 if frame == 0 else 1]
    ref = tiny["ref"][key][frame]
    err = rel_err(ours, ref)
    print(f"{key}[{frame}]: max|ours-ref|/max|ref| = {err:.2e}")
    assert err <= TOL, f"{key}[{frame}]: relative error {err:.3e} > {TOL}"


def test_output_shapes_and_dtypes(tiny, head_outputs):
    H, W = tiny["image_hw"]
    pred, conf = head_outputs["depth_head"]
    chex.assert_shape(pred, (1, 2, H, W, 1))
    chex.assert_shape(conf, (1, 2, H, W))
    pts, pconf = head_outputs["point_head"]
    chex.assert_shape(pts, (1, 2, H, W, 3))
    chex.assert_shape(pconf, (1, 2, H, W))
    chex.assert_type([pred, conf, pts, pconf], jnp.float32)
    chex.assert_tree_all_finite([pred, conf, pts, pconf])
    assert np.all(pred > 0) and np.all(conf > 1) and np.all(pconf > 1)


def test_select_layers_list_dict_stacked():
    """A list, a stacked array and a ``{layer: tokens}`` dict select the same layers."""
    layers = [jnp.full((1, 1, 3, 2), float(i)) for i in range(6)]
    want = [0, 2, 3, 5]
    for tokens in (layers, tuple(layers), jnp.stack(layers), {i: layers[i] for i in want}):
        got = dpt.select_layers(tokens, want)
        assert [float(g[0, 0, 0, 0]) for g in got] == [0.0, 2.0, 3.0, 5.0]


def test_frame_chunks_match_unchunked(tiny, head_outputs):
    """lax.map over frame chunks (here 1 frame each, with the batch axis flattened) changes nothing."""
    head = DPTHead(tiny["cfg"].depth_head)
    pred, conf = jax.jit(
        lambda p, t: head.apply({"params": p}, t, tiny["image_hw"], tiny["patch_start_idx"], frames_chunk_size=1)
    )(tiny["params"]["depth_head"], tiny["tokens"])
    ref_pred, ref_conf = head_outputs["depth_head"]
    assert rel_err(pred, ref_pred) < 1e-6
    assert rel_err(conf, ref_conf) < 1e-6


# ----------------------------------------------------------------------------- feature-only path


SMALL = DPTHeadConfig(
    dim_in=32,
    output_dim=4,
    activation="inv_log",
    features=16,
    out_channels=(8, 8, 16, 16),
    intermediate_layer_idx=(0, 2, 3, 5),
)


def test_feature_only_shape_down_ratio_2():
    """Odd patch grid 3x5 (42x70 px), down_ratio 2, no pos-embed: features [B,S,21,35,F]."""
    cfg = dataclasses.replace(SMALL, feature_only=True, pos_embed=False, down_ratio=2)
    B, S, hw = 2, 3, (3 * 14, 5 * 14)
    tokens = [jnp.asarray(np.random.default_rng(i).normal(size=(B, S, 5 + 15, 32)), jnp.float32) for i in range(6)]
    head = DPTHead(cfg)
    params = _random_params(head, tokens, hw, 5)
    assert "output_conv2_0" not in params["scratch"]
    assert params["scratch"]["output_conv1"]["kernel"].shape == (3, 3, 16, 16)
    run = jax.jit(lambda p, t: head.apply({"params": p}, t, hw, 5))
    out = run(params, tokens)
    chex.assert_shape(out, (B, S, 21, 35, 16))
    chex.assert_type(out, jnp.float32)
    chex.assert_tree_all_finite(out)
    # frames are independent: one frame alone gives the same features
    one = run(params, [t[1:2, 2:3] for t in tokens])
    assert rel_err(one[0, 0], out[1, 2]) < 1e-6


def test_missing_layers_raise_clear_error():
    cfg = SMALL
    head = DPTHead(cfg)
    short = [jnp.zeros((1, 1, 20, 32))] * 4  # needs layer 5
    with pytest.raises(ValueError, match=r"layers \[0, 2, 3, 5\].*only 4 layers.*missing \[5\]"):
        head.init(jax.random.key(0), short, (42, 70), 5)
    with pytest.raises(ValueError, match=r"missing \[2, 5\]"):
        head.init(jax.random.key(0), {0: short[0], 3: short[0]}, (42, 70), 5)


def test_wrong_token_count_raises():
    tokens = [jnp.zeros((1, 1, 21, 32))] * 6
    with pytest.raises(ValueError, match="patches"):
        DPTHead(SMALL).init(jax.random.key(0), tokens, (42, 70), 5)


# ----------------------------------------------------------------------------- pure helpers


def test_bilinear_align_corners_hand_example():
    x = np.array([[0.0, 1.0], [2.0, 3.0]], np.float32)[None, :, :, None]
    y = dpt.bilinear_align_corners(jnp.asarray(x), (3, 5))
    expected = np.array(
        [[0.0, 0.25, 0.5, 0.75, 1.0], [1.0, 1.25, 1.5, 1.75, 2.0], [2.0, 2.25, 2.5, 2.75, 3.0]], np.float32
    )
    np.testing.assert_allclose(np.asarray(y)[0, :, :, 0], expected, atol=1e-7)
    # 3 -> 2 samples the two corners only; 3 -> 4 samples at 0, 2/3, 4/3, 2
    z = dpt.bilinear_align_corners(jnp.asarray([[[[0.0], [3.0], [9.0]]]]), (1, 4))
    np.testing.assert_allclose(np.asarray(z)[0, 0, :, 0], [0.0, 2.0, 5.0, 9.0], atol=1e-6)
    c = dpt.bilinear_align_corners(jnp.asarray([[[[0.0], [3.0], [9.0]]]]), (1, 2))
    np.testing.assert_allclose(np.asarray(c)[0, 0, :, 0], [0.0, 9.0])


def test_conv_transpose_matches_direct_loop():
    rng = np.random.default_rng(0)
    n, h, w, ci, co, s = 2, 2, 3, 3, 4, 2
    x = rng.normal(size=(n, h, w, ci)).astype(np.float32)
    k = rng.normal(size=(s, s, ci, co)).astype(np.float32)
    b = rng.normal(size=(co,)).astype(np.float32)
    ref = np.zeros((n, s * h, s * w, co), np.float64)
    for i in range(h):
        for j in range(w):
            for a in range(s):
                for bb in range(s):
                    ref[:, s * i + a, s * j + bb] = x[:, i, j] @ k[a, bb]
    ref += b
    y = dpt.conv_transpose_stride(jnp.asarray(x), jnp.asarray(k), jnp.asarray(b))
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("s, c", [(4, 64), (2, 128)])
def test_conv_transpose_reads_its_kernel_in_place(s, c):
    """The compiled ConvTranspose holds no kernel-sized array but the kernel itself: its
    per-tap products read the ``[C_in, C_out]`` slices where they lie (as one product over
    ``[C_in, s s C_out]``, XLA:CPU copies the kernel into that layout on every call)."""
    x = jax.ShapeDtypeStruct((1, 3, 5, c), jnp.float32)  # no other array of the kernel's size
    k = jax.ShapeDtypeStruct((s, s, c, c), jnp.float32)
    hlo = jax.jit(dpt.conv_transpose_stride).lower(x, k).compile().as_text()
    made = re.findall(r"= f32\[([\d,]+)\]\S* (?!parameter\(|bitcast\()([\w-]+)\(", hlo)  # (dims, op)
    kernel_sized = [op for dims, op in made if math.prod(map(int, dims.split(","))) == s * s * c * c]
    assert not kernel_sized, kernel_sized


@pytest.mark.parametrize("h", [4, 5, 6, 7])
def test_stride2_conv_size_and_padding(h):
    """resize_layers_3 gives floor((h-1)/2)+1 and pads (1,1) on both sides (not SAME's (0,1))."""
    w, c = h + 1, 2
    rng = np.random.default_rng(h)
    x = rng.normal(size=(1, h, w, c)).astype(np.float32)
    k = rng.normal(size=(3, 3, c, c)).astype(np.float32)
    conv = dpt._conv(c, 3, "conv", stride=2)
    y = np.asarray(conv.apply({"params": {"kernel": k, "bias": np.zeros(c, np.float32)}}, jnp.asarray(x)))
    oh, ow = dpt.stride2_out_size(h), dpt.stride2_out_size(w)
    assert y.shape == (1, oh, ow, c) == (1, (h - 1) // 2 + 1, (w - 1) // 2 + 1, c)
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    ref = np.zeros((oh, ow, c))
    for i in range(oh):
        for j in range(ow):
            ref[i, j] = np.einsum("abc,abco->o", xp[0, 2 * i : 2 * i + 3, 2 * j : 2 * j + 3], k)
    np.testing.assert_allclose(y[0], ref, rtol=1e-5, atol=1e-5)


def _primitives(fn, *args) -> set:
    return {eqn.primitive.name for eqn in jax.make_jaxpr(fn)(*args).jaxpr.eqns}


DEEP = dpt.PATCH_GEMM_MIN_CHANNELS


@pytest.mark.parametrize(
    "k, stride, hw, channels, formulation",
    [
        (1, 1, (9, 11), 16, "dot_general"),  # a 1 x 1 conv: a product over the channels
        (3, 1, (8, 8), DEEP, "dot_general"),  # 64 output pixels, deep: one GEMM over the patches
        (3, 2, (9, 14), DEEP, "dot_general"),  # stride 2: 5 x 7 out
        (3, 1, (8, 8), DEEP - 1, "conv_general_dilated"),  # too few channels: the convolution
        (3, 1, (9, 8), DEEP, "conv_general_dilated"),  # 72 output pixels: the convolution
    ],
)
def test_conv2d_formulation_by_map_size_gives_the_convolution(k, stride, hw, channels, formulation):
    """conv2d computes lax's convolution (PyTorch's padding k // 2) in the formulation picked by
    the output map's size and depth, to float32 rounding (the products sum in another order)."""
    rng = np.random.default_rng(k * 10 + stride)
    x = jnp.asarray(rng.normal(size=(2, *hw, channels)).astype(np.float32))
    kernel = jnp.asarray(rng.normal(size=(k, k, channels, 8)).astype(np.float32))
    p = k // 2
    ref = jax.lax.conv_general_dilated(
        x, kernel, (stride, stride), ((p, p), (p, p)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )

    def fn(x, w):
        return dpt.conv2d(x, w, stride)

    used = _primitives(fn, x, kernel)
    assert formulation in used and ({"dot_general", "conv_general_dilated"} - {formulation}).isdisjoint(used)
    y = jax.jit(fn)(x, kernel)
    assert y.shape == ref.shape
    assert rel_err(y, ref) < TOL


def test_uv_position_embedding():
    h, w, c, aspect = 3, 5, 8, 84 / 56
    pe = dpt.uv_position_embedding(h, w, c, aspect)
    assert pe.shape == (h, w, c) and pe.dtype == np.float32
    # independent float64 formula
    diag = np.sqrt(aspect**2 + 1)
    xs = np.linspace(-aspect / diag * (w - 1) / w, aspect / diag * (w - 1) / w, w)
    ys = np.linspace(-1 / diag * (h - 1) / h, 1 / diag * (h - 1) / h, h)
    om = 1.0 / 100.0 ** (np.arange(c // 4) / (c / 4))
    ex = np.concatenate([np.sin(xs[:, None] * om), np.cos(xs[:, None] * om)], -1)  # [w, c/2]
    ey = np.concatenate([np.sin(ys[:, None] * om), np.cos(ys[:, None] * om)], -1)  # [h, c/2]
    ref = np.concatenate([np.broadcast_to(ex[None], (h, w, c // 2)), np.broadcast_to(ey[:, None], (h, w, c // 2))], -1)
    np.testing.assert_allclose(pe, ref, atol=1e-7)
    # the centre column has x = 0: sin 0, cos 1
    np.testing.assert_array_equal(pe[:, 2, : c // 4], 0.0)
    np.testing.assert_array_equal(pe[:, 2, c // 4 : c // 2], 1.0)
    with pytest.raises(ValueError, match="divisible by 4"):
        dpt.uv_position_embedding(2, 2, 6, 1.0)


def test_activations():
    y = jnp.asarray([[-2.0, 0.0, 1.5, 0.3]])
    pts, conf = dpt.activate_head(y, "inv_log", "expp1")
    np.testing.assert_allclose(pts, [[-np.expm1(2.0), 0.0, np.expm1(1.5)]], rtol=1e-6)
    np.testing.assert_allclose(conf, [1 + np.exp(0.3)], rtol=1e-6)
    pts, conf = dpt.activate_head(y, "exp", "sigmoid")
    np.testing.assert_allclose(pts, np.exp([[-2.0, 0.0, 1.5]]), rtol=1e-6)
    np.testing.assert_allclose(conf, [1 / (1 + np.exp(-0.3))], rtol=1e-6)
    for act in ("linear", "relu", "norm_exp", "norm", "xy_inv_log", "sigmoid"):
        p, c = dpt.activate_head(y, act, "expp0")
        chex.assert_shape([p, c], [(1, 3), (1,)])
    with pytest.raises(ValueError, match="unknown"):
        dpt.activate_head(y, "tanh", "expp1")
