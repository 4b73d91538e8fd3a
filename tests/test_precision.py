"""Mixed precision (xsv_jax.model.precision): bfloat16 dense weights, float32 everything else.

Parity bounds of the bf16 run, measured against the float32 run over the same *float* cache
(``quant=None``: an INT4 cache would add its own rounding noise and eat the margin), pruned to
two frames' tokens, on the tiny reference model's 10 frames. Measured (max |bf16 - f32| / max
|f32|): pose_enc 5.1e-3, depth 2.3e-3, depth_conf 2.8e-3, world_points 7.0e-3,
world_points_conf 3.7e-3. Each bound is three times its measurement. bf16 keeps 8 significant
bits, so each rounded product input is off by at most 2^-9 (2e-3) relative; a dense layer that
drops its bias or reads the wrong weights is off by O(1). The float32 model stays bit-for-bit
what it was (the first test).
"""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xsv_jax
from conftest import rel_err, tiny_path
from xsv_jax.model import precision
from xsv_jax.model.layers import Dense

#: Three times the measured bf16 error of each output (module docstring).
BF16_BOUNDS = {
    "pose_enc": 1.6e-2,
    "depth": 7e-3,
    "depth_conf": 9e-3,
    "world_points": 2.1e-2,
    "world_points_conf": 1.2e-2,
}
OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def test_float32_dense_is_flax_dense():
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 5, 24))
    ours, theirs = Dense(16), nn.Dense(16)
    p_ours = ours.init(jax.random.PRNGKey(1), x)["params"]
    p_theirs = theirs.init(jax.random.PRNGKey(1), x)["params"]
    assert p_ours["kernel"].shape == (16, 24)  # [out, in]: flax's, transposed
    np.testing.assert_array_equal(p_ours["kernel"], p_theirs["kernel"].T)  # same initialiser draws
    np.testing.assert_array_equal(p_ours["bias"], p_theirs["bias"])
    # The same sums over `in`; XLA may pick another GEMM kernel for the other operand layout.
    np.testing.assert_allclose(
        ours.apply({"params": p_ours}, x), theirs.apply({"params": p_theirs}, x), rtol=1e-6, atol=1e-6
    )


def test_bf16_kernel_multiplies_in_bf16_and_accumulates_in_f32():
    x = jax.random.normal(jax.random.PRNGKey(0), (4, 32))
    layer = Dense(8)
    params = precision.cast_matmul_weights(layer.init(jax.random.PRNGKey(1), x))
    assert params["params"]["kernel"].dtype == jnp.bfloat16
    assert params["params"]["kernel"].shape == (8, 32)  # [out, in], torch's nn.Linear layout
    assert params["params"]["bias"].dtype == jnp.float32
    jaxpr = jax.make_jaxpr(layer.apply)(params, x)
    dots = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "dot_general"]
    assert len(dots) == 1
    assert [v.aval.dtype for v in dots[0].invars] == [jnp.bfloat16, jnp.bfloat16]
    assert dots[0].outvars[0].aval.dtype == jnp.float32
    y = layer.apply(params, x)
    assert y.dtype == jnp.float32
    k = np.asarray(params["params"]["kernel"].astype(jnp.float32))
    expected = np.asarray(x.astype(jnp.bfloat16).astype(jnp.float32)) @ k.T
    np.testing.assert_allclose(np.asarray(y), expected, rtol=1e-5, atol=1e-6)


def test_cast_matmul_weights_casts_dense_kernels_only():
    config = xsv_jax.ModelConfig.tiny()
    params = xsv_jax.random_params(config, 0)
    cast = precision.cast_matmul_weights(params, "bfloat16")
    seen = {"bf16": 0, "f32": 0, "cast_elements": 0}

    def check(path, before, after):
        keys = tuple(k.key for k in path)
        dense = keys[-1] == "kernel" and before.ndim == 2 and keys[0] not in precision.FLOAT32_MODULES
        assert after.dtype == (jnp.bfloat16 if dense else before.dtype), keys
        seen["bf16" if dense else "f32"] += 1
        seen["cast_elements"] += before.size if dense else 0

    jax.tree_util.tree_map_with_path(check, params, cast)
    assert seen["bf16"] > 0 and seen["f32"] > 0
    assert precision.matmul_dtype(params) == "float32"
    assert precision.matmul_dtype(cast) == "bfloat16"
    assert precision.matmul_dtype(precision.cast_matmul_weights(cast, "float32")) == "float32"
    # each cast element takes 2 bytes instead of 4
    tree_nbytes = xsv_jax.kvcache.cache.tree_nbytes
    assert tree_nbytes(cast) == tree_nbytes(params) - 2 * seen["cast_elements"]


@pytest.mark.parametrize("dtype", ["float16", "int8", "fp8"])
def test_unknown_matmul_dtype_is_refused(dtype):
    with pytest.raises(ValueError, match="matmul_dtype must be one of"):
        precision.check_matmul_dtype(dtype)


@pytest.fixture(scope="module")
def runs(tiny_model):
    config, params, images, _ = tiny_model
    cache = xsv_jax.CacheConfig(max_tokens=2 * config.tokens_per_frame(images.shape[1:3]), quant=None, record_ids=True)
    bf16 = precision.cast_matmul_weights(params, "bfloat16")
    return {
        name: xsv_jax.stream_scan(p, images, config=config, cache=cache)
        for name, p in (("float32", params), ("bfloat16", bf16))
    }


@pytest.mark.parametrize("name", OUTPUTS)
def test_bf16_stream_within_bound_of_float32(runs, name):
    ref, ours = np.asarray(runs["float32"][name]), np.asarray(runs["bfloat16"][name])
    assert ours.dtype == np.float32 and ours.shape == ref.shape
    assert np.isfinite(ours).all()
    err = rel_err(ours, ref)
    assert err <= BF16_BOUNDS[name]
    assert err > 1e-6  # the products really ran in bf16 (float32 agrees to ~1e-7 with itself)


def test_bf16_keeps_the_cache_layout(runs, tiny_model):
    config, params, images, _ = tiny_model
    cache = xsv_jax.CacheConfig(max_tokens=2 * config.tokens_per_frame(images.shape[1:3]))
    bf16 = precision.cast_matmul_weights(params, "bfloat16")
    state = xsv_jax.init_state(config, cache, image_hw=images.shape[1:3])
    structure = jax.tree.map(lambda a: (a.shape, a.dtype), state)
    step = jax.jit(lambda s, f: xsv_jax.stream_step(bf16, s, f, config=config, cache=cache))
    for frame in images[:3]:  # traced (shapes and dtypes only): no program compiled
        state, _ = jax.eval_shape(step, state, frame[None])
    assert jax.tree.map(lambda a: (a.shape, a.dtype), state) == structure  # packed codes, f32 scales


def test_load_pretrained_matmul_dtype(tiny_model):
    config = tiny_model[0]
    params, _ = xsv_jax.load_pretrained(tiny_path("weights.safetensors"), config, matmul_dtype="bfloat16")
    assert precision.matmul_dtype(params) == "bfloat16"
    assert params["aggregator"]["frame_blocks_0"]["attn"]["qkv"]["kernel"].dtype == jnp.bfloat16
    assert params["camera_head"]["trunk_0"]["attn"]["qkv"]["kernel"].dtype == jnp.float32
    with pytest.raises(ValueError, match="matmul_dtype"):
        xsv_jax.load_pretrained(tiny_path("weights.safetensors"), config, matmul_dtype="float16")
