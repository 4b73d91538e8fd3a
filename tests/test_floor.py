"""A step's floor (xsv_jax.model.floor): its products are the FLOPs the model counts, each in the
dtype the model runs it in; the floor is the count-weighted sum of measured times."""

import hypothesis
import hypothesis.strategies as st
import jax
import numpy as np
import pytest

from xsv_jax import ModelConfig
from xsv_jax.model import floor, precision
from xsv_jax.model.flops import flops_per_frame
from xsv_jax.model.network import random_params


@st.composite
def _configs_and_frames(draw):
    """A small architecture, a frame size, the keys of a global layer and the camera trunk's."""
    config = ModelConfig.tiny(
        width=draw(st.sampled_from([64, 128, 192])),
        depth=draw(st.integers(1, 4)),
        camera_heads=draw(st.sampled_from([1, 2, 4])),
    )
    hw = (14 * draw(st.integers(1, 8)), 14 * draw(st.integers(1, 8)))
    n = config.tokens_per_frame(hw)
    keys = draw(st.integers(n, 40 * n))
    iters = config.camera_head.num_iterations
    camera = draw(st.none() | st.lists(st.integers(1, 200), min_size=iters, max_size=iters))
    return config, hw, keys, camera


@hypothesis.settings(max_examples=60, deadline=None)
@hypothesis.given(_configs_and_frames())
def test_products_are_every_flop_the_model_counts(drawn):
    """The products' FLOPs add up to flops_per_frame's total (the oracle: its per-layer formulas),
    and a product appears once per shape, kind and module."""
    config, hw, keys, camera = drawn
    products = floor.step_products(config, hw, keys, camera)
    assert sum(p.flops for p in products) == pytest.approx(
        flops_per_frame(config, hw, keys, camera)["total"], rel=1e-12
    )
    distinct = [(p.shape, p.kind, p.module) for p in products]
    assert len(distinct) == len(set(distinct))
    assert all(p.count >= 1 and min(p.batch, p.m, p.k, p.n) >= 1 for p in products)


def test_released_model_products():
    """The released model at 112 x 112: 72 blocks of 69 tokens (24 DINO, 24 frame, 24 global), the
    camera trunk's 16 one-token layers, and the global attention over the keys told."""
    products = floor.step_products(ModelConfig(), (112, 112), 345, [9, 10, 11, 12])
    qkv = [p for p in products if p.kind == "linear" and (p.m, p.k, p.n) == (69, 1024, 3072)]
    assert [p.count for p in qkv] == [72]
    glob = [p for p in products if p.kind == "attention" and p.m == 69 and 345 in (p.k, p.n)]
    assert sorted((p.batch, p.k, p.n, p.layout, p.count) for p in glob) == [
        (16, 64, 345, "nt", 24),
        (16, 345, 64, "nn", 24),
    ]
    trunk_fc1 = [p for p in products if p.module == "camera_head" and (p.m, p.k, p.n) == (1, 2048, 8192)]
    assert [p.count for p in trunk_fc1] == [16]


def test_product_dtype_is_the_dtype_of_the_weights_it_reads():
    """Under a bfloat16 matmul dtype a linear product runs in the dtype its module's 2-D kernels
    are cast to by precision.cast_matmul_weights (the oracle); convolutions and attention stay
    float32, and everything is float32 without mixed precision."""
    config = ModelConfig.tiny()
    cast = precision.cast_matmul_weights(random_params(config, 0), "bfloat16")
    kernel_dtypes = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(cast)[0]:
        if path[-1].key == "kernel" and np.ndim(leaf) == 2:
            kernel_dtypes.setdefault(path[0].key, set()).add(np.dtype(leaf.dtype).name)
    assert all(len(d) == 1 for d in kernel_dtypes.values()), kernel_dtypes
    products = floor.step_products(config, (56, 84), 200)
    assert {p.module for p in products if p.kind == "linear"} == set(kernel_dtypes)
    for p in products:
        expected = next(iter(kernel_dtypes[p.module])) if p.kind == "linear" else "float32"
        assert floor.product_dtype(p, "bfloat16") == expected, p
        assert floor.product_dtype(p, "float32") == "float32"
    assert {floor.product_dtype(p, "bfloat16") for p in products} == {"float32", "bfloat16"}


@hypothesis.settings(max_examples=30, deadline=None)
@hypothesis.given(st.data())
def test_floor_is_the_count_weighted_sum_of_the_times(data):
    """floor_seconds against a slow oracle: each product's count times its dtype's time."""
    products = floor.step_products(ModelConfig.tiny(), (56, 84), data.draw(st.integers(64, 2000)))
    times = st.floats(1e-6, 1.0)
    seconds = {d: {p.shape: data.draw(times) for p in products} for d in ("float32", "bfloat16")}
    dtype = data.draw(st.sampled_from(["float32", "bfloat16"]))
    expected = 0.0
    for p in products:
        for _ in range(p.count):
            expected += seconds[floor.product_dtype(p, dtype)][p.shape]
    assert floor.floor_seconds(products, seconds, dtype) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_measure_times_each_shape_once(dtype):
    """Every distinct shape gets one positive time, in both layouts and as a convolution."""
    shapes = [
        (1, 3, 8, 16, "nt", ()),
        (2, 3, 8, 5, "nn", ()),
        (1, 3, 8, 16, "nt", ()),
        (1, 12, 36, 5, "nn", (3, 4, 3, 1)),
    ]
    seconds = floor.measure(shapes, dtype, reps=2, min_s=0.0, cold_bytes=1 << 16)
    assert set(seconds) == set(shapes) and all(s > 0 for s in seconds.values())


def test_convolutions_carry_their_geometry():
    """A k x k convolution's GEMM is its output pixels x k*k*c_in x c_out over an input map that
    gives those pixels at its stride (padding k // 2); 1 x 1 ones and transposed ones are GEMMs."""
    products = floor.step_products(ModelConfig(), (112, 154), 200)
    convs = [p for p in products if p.kind == "conv"]
    assert any(p.spatial for p in convs) and any(not p.spatial for p in convs)
    for p in convs:
        if p.spatial:
            h, w, k, stride = p.spatial
            assert k > 1 and p.k % (k * k) == 0
            assert p.m == ((h - 1) // stride + 1) * ((w - 1) // stride + 1)
    assert {p.spatial[3] for p in convs if p.spatial} == {1, 2}


@pytest.mark.parametrize(
    "shapes, dtype",
    [
        ([(1, 3, 8, 16, "tn", ())], "float32"),
        ([(1, 0, 8, 16, "nt", ())], "float32"),
        ([(1, 3, 8, 16, "nt")], "float32"),
        ([(1, 3, 8, 16, "nt", (3, 3))], "float32"),
        ([], "int8"),
    ],
)
def test_measure_refuses_bad_shapes_and_dtypes(shapes, dtype):
    with pytest.raises(ValueError, match="shape is|dtype must be"):
        floor.measure(shapes, dtype)
