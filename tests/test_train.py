"""Training: gradients through the forward, remat, the distillation loss, the optimizer and the
train step. (Gradients through the stream and the cache are in tests/test_train_stream.py, a
module of its own so that the two halves can run on different test workers.)

Everything runs on a tiny random model (no fixtures); the expensive programs (gradients of the
whole model) are compiled once per module and shared between tests: the plain loss's value,
aux terms and gradients come from one program, the packed stream's outputs and gradients from
another.
"""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xsv_jax
from conftest import count_calls
from xsv_jax import scene, train
from xsv_jax.model.config import ModelConfig

HW = (28, 42)  # a 2x3 patch grid: 11 tokens per frame
FRAMES = 3

# Leaves whose gradient is zero by construction, not by a bug:
ZERO_GRAD_LEAVES = {
    # only reaches the outputs through the camera head's stop_gradient on the pose fed back
    "camera_head/empty_pose_tokens",
    # DINOv2's masking token: used only for masked-image training, never at inference
    "aggregator/patch_embed/mask_token",
}


def tiny_config() -> ModelConfig:
    # head_dim 64 in the aggregator *and* the camera trunk (2 heads of 128), so the default
    # xstream cache quantizes both: every path from frame 0 to later frames crosses a quantized cache
    return ModelConfig.tiny(width=64, depth=1, camera_heads=2)


def paths(tree):
    return {train._path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def make_setup():
    """(config, teacher, student, batch) of the tiny training problem (also tests/test_train_stream.py)."""
    config = tiny_config()
    # NumPy draws (xsv_jax.random_params), not the compiled flax init: the same tree and shapes
    # without compiling the whole init (~25 s here; examples/distill.py still runs init_params)
    teacher = xsv_jax.random_params(config, seed=0)
    student = xsv_jax.random_params(config, seed=1)  # a different init
    images = scene.synthetic_scene(num_frames=FRAMES, image_hw=HW)["images"]
    batch = {"images": jnp.asarray(images)[None]}  # [1, S, H, W, 3]
    return config, teacher, student, batch


@pytest.fixture(scope="module")
def setup():
    return make_setup()


def _grad_fn(config, remat):
    """``(loss, aux), grads`` of the distillation loss w.r.t. the student."""

    def loss(student, teacher, batch):
        return train.distillation_loss(student, teacher, batch, config=config, remat=remat)

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


@pytest.fixture(scope="module")
def plain(setup):
    """``(loss, aux), grads`` of the float32 batch student (one compilation for the module)."""
    config, teacher, student, batch = setup
    return _grad_fn(config, remat=False)(student, teacher, batch)


@pytest.fixture(scope="module")
def plain_grads(plain):
    return plain[1]


# ------------------------------------------------------------------------ gradients: forward
def test_gradients_finite_and_nonzero_for_every_leaf(plain_grads):
    grads = paths(plain_grads)
    chex.assert_tree_all_finite(plain_grads)
    zero = sorted(name for name, g in grads.items() if not np.any(np.asarray(g)))
    assert zero == sorted(ZERO_GRAD_LEAVES), f"unexpected zero-gradient leaves: {set(zero) ^ ZERO_GRAD_LEAVES}"


def test_remat_gradients_equal_plain_gradients(setup, plain_grads):
    config, teacher, student, batch = setup
    remat = _grad_fn(config, remat=True)(student, teacher, batch)[1]
    for (name, a), b in zip(paths(plain_grads).items(), jax.tree.leaves(remat)):
        a, b = np.asarray(a), np.asarray(b)
        scale = max(np.abs(a).max(), 1e-30)
        assert np.abs(a - b).max() <= 1e-4 * scale, name


# ------------------------------------------------------------------------------ loss pieces
# jitted: run op by op, every primitive of the losses would compile on its own
confidence_regression_loss = jax.jit(
    train.confidence_regression_loss, static_argnames=("alpha", "grad_weight", "normal_scales")
)
normal_loss = jax.jit(train.normal_loss, static_argnames=("scales",))
camera_loss = jax.jit(train.camera_loss, static_argnames=("delta", "weights"))


def test_camera_loss_components_and_weights():
    target = jnp.zeros((1, 2, 9))
    pred = target.at[..., 0:3].set(0.05).at[..., 3:7].set(1.0).at[..., 7:9].set(0.3)
    # T: quadratic 0.5 * 0.05^2 / 0.1; quaternion: linear 1 - 0.05; FoV: 0.3 - 0.05, weight 0.5
    want = 0.0125 + 0.95 + 0.5 * 0.25
    np.testing.assert_allclose(float(camera_loss(pred, target)), want, rtol=1e-6)


@pytest.mark.parametrize("channels", [1, 3])
def test_confidence_regression_is_scale_shift_invariant(channels):
    # B = 1: each map is normalised by its own mean distance and the scale / shift fit pools the
    # batch (as the reference), so an affine copy is recovered exactly for one map at a time
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    pred = jax.random.uniform(k1, (1, 14, 14, channels), minval=0.5, maxval=2.0)
    shift = jnp.array([0.3] * channels) if channels == 1 else jnp.array([0.3, -0.2, 0.1])
    target = 2.5 * pred + shift  # an exact affine copy
    conf = jnp.full((1, 14, 14), np.e)
    valid = jnp.ones((1, 14, 14), bool)
    loss, parts = confidence_regression_loss(pred, target, conf, valid, alpha=0.1)
    # the normal term of identical point maps is its corner floor (see train.normal_loss)
    floor = float(normal_loss(target, target)) if channels == 3 else 0.0
    assert float(parts["l1"]) < 1e-5 and float(parts["main"]) < 1e-4
    np.testing.assert_allclose(float(parts["grad"]), floor, atol=1e-3)
    np.testing.assert_allclose(float(parts["reg"]), -0.1, rtol=1e-6)  # -alpha * log(e)
    np.testing.assert_allclose(float(loss), floor - 0.1, atol=1e-3)
    worse, _ = confidence_regression_loss(pred, target + jax.random.normal(k2, target.shape), conf, valid)
    assert float(worse) > float(loss) + 0.1


def test_normal_loss_zero_for_similar_maps_and_large_for_noise():
    pts = jax.random.normal(jax.random.PRNGKey(0), (1, 12, 16, 3))
    # identical up to scale: only the four zero corner normals per scale count (1 - cos 0);
    # not shift-invariant at the border, where the reference pads with zeros
    floor = np.mean([1.0 / (12 * 16), 1.0 / (6 * 8), 1.0 / (3 * 4)])
    np.testing.assert_allclose(float(normal_loss(pts, 3.0 * pts)), floor, atol=1e-5)
    np.testing.assert_allclose(float(normal_loss(pts, pts)), floor, atol=1e-6)
    assert float(normal_loss(pts, jax.random.normal(jax.random.PRNGKey(1), pts.shape))) > 0.5


def test_stream_student_matches_batch_student_on_dense_terms(setup, plain):
    config, teacher, student, batch = setup
    g = jax.jit(
        lambda s, t, b: train.distillation_loss(
            s, t, b, config=config, student_cache=xsv_jax.CacheConfig(policy="unbounded")
        )[1]
    )
    (_, batch_aux), _ = plain  # the batch student's terms, from the gradient program
    stream_aux = g(student, teacher, batch)
    # (not pmap_grad: normals of the nearly planar, bilinearly upsampled point maps of a random
    # model turn 1e-7 output differences into 1e-3 changes of 1 - cos)
    for k in ("depth", "depth_l1", "depth_grad", "pmap_l1", "pmap_main", "pmap_reg"):
        np.testing.assert_allclose(float(stream_aux[k]), float(batch_aux[k]), rtol=1e-4, err_msg=k)
    assert np.isfinite(float(stream_aux["camera"]))


def test_bf16_compute_is_the_inference_mixed_precision(setup, plain):
    """compute_dtype=bf16 casts the dense kernels as xsv_jax.model.precision does: their products
    run in bf16 (with float32 accumulation), the master params and gradients stay float32."""
    config, teacher, student, batch = setup

    def loss(s, t, b, dtype):
        return train.distillation_loss(s, t, b, config=config, compute_dtype=dtype)[0]

    def dense_dots(dtype):
        """(kernel shape, kernel dtype, result dtype) of every dot_general with a 2-D right operand
        the loss traces, and whether any operand of any dot is bf16."""
        found, any_bf16 = [], []

        def walk(jaxpr):
            for eqn in jaxpr.eqns:
                if eqn.primitive.name == "dot_general":
                    rhs = eqn.invars[1].aval
                    any_bf16.append(any(v.aval.dtype == jnp.bfloat16 for v in eqn.invars))
                    if rhs.ndim == 2:
                        found.append((tuple(rhs.shape), str(rhs.dtype), str(eqn.outvars[0].aval.dtype)))
                for value in eqn.params.values():
                    for sub in value if isinstance(value, (tuple, list)) else (value,):
                        if hasattr(sub, "eqns") or hasattr(sub, "jaxpr"):
                            walk(getattr(sub, "jaxpr", sub))

        walk(jax.make_jaxpr(functools.partial(loss, dtype=dtype))(student, teacher, batch).jaxpr)
        return found, any(any_bf16)

    def kernel_shapes(params, camera):
        shapes = set()
        for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
            keys = [getattr(k, "key", None) for k in path]
            if keys[-1] == "kernel" and leaf.ndim == 2 and (keys[0] == "camera_head") == camera:
                shapes.add(tuple(leaf.shape))
        return shapes

    camera, other = kernel_shapes(student, True), kernel_shapes(student, False)
    mixed, _ = dense_dots(jnp.bfloat16)
    cast = [(d, out) for shape, d, out in mixed if shape in other - camera]
    kept = [d for shape, d, _ in mixed if shape in camera - other]
    assert cast and set(cast) == {("bfloat16", "float32")}  # bf16 products, f32 results
    assert kept and set(kept) == {"float32"}  # the camera head stays float32
    assert not dense_dots(None)[1]
    grads = jax.eval_shape(jax.grad(functools.partial(loss, dtype=jnp.bfloat16)), student, teacher, batch)
    assert {g.dtype for g in jax.tree.leaves(grads)} == {jnp.dtype(jnp.float32)}
    loss16 = float(jax.jit(functools.partial(loss, dtype=jnp.bfloat16))(student, teacher, batch))
    loss32 = float(plain[0][0])  # the float32 loss, from the gradient program
    assert loss16 != loss32
    np.testing.assert_allclose(loss16, loss32, rtol=3e-2)  # a few bf16 roundings per block
    with pytest.raises(ValueError, match="matmul_dtype"):
        loss(student, teacher, batch, jnp.float16)


# --------------------------------------------------------------------- optimizer and freezing
def test_freeze_and_decay_masks(setup):
    params = xsv_jax.abstract_params(setup[0])
    frozen = paths(train.freeze_mask(params))
    assert all(v for k, v in frozen.items() if k.startswith("aggregator/patch_embed/"))
    assert frozen["aggregator/camera_token"] and frozen["aggregator/register_token"]
    assert not any(v for k, v in frozen.items() if not k.startswith(train.FROZEN_DEFAULT))
    # a path prefix matches whole components only
    assert not any(paths(train.freeze_mask(params, ("aggregator/patch",))).values())
    decay = paths(train.decay_mask(params))
    assert decay["aggregator/global_blocks_0/attn/qkv/kernel"] and decay["depth_head/projects_0/kernel"]
    assert decay["aggregator/camera_token"] and decay["aggregator/patch_embed/pos_embed"]
    for name in (
        "aggregator/global_blocks_0/attn/qkv/bias",
        "aggregator/global_blocks_0/ls1/gamma",
        "aggregator/frame_blocks_0/norm1/scale",
        "camera_head/token_norm/scale",
        "aggregator/patch_embed/norm/scale",
    ):
        assert not decay[name], name


def test_schedule_warmup_then_cosine():
    sched = train.make_schedule(1e-3, warmup_steps=10, total_steps=110, min_lr=1e-5)
    np.testing.assert_allclose(
        [float(sched(0)), float(sched(5)), float(sched(10)), float(sched(110))], [0.0, 5e-4, 1e-3, 1e-5], rtol=1e-5
    )
    mid = [float(sched(i)) for i in range(10, 111, 10)]
    assert all(a > b for a, b in zip(mid, mid[1:]))
    np.testing.assert_allclose(float(sched(60)), 1e-5 + 0.5 * (1e-3 - 1e-5), rtol=1e-5)


def test_optimizer_zero_updates_on_frozen_leaves():
    params = {
        "aggregator": {"patch_embed": {"w": jnp.ones((3, 3))}, "camera_token": jnp.ones((1, 2))},
        "head": {"kernel": jnp.ones((3, 3)), "bias": jnp.ones(3)},
    }
    grads = jax.tree.map(lambda x: 100.0 * jnp.ones_like(x), params)
    opt = train.make_optimizer(lr=1e-2, warmup_steps=0, total_steps=10, weight_decay=0.0)
    state = opt.init(params)
    updates, state = jax.jit(opt.update)(grads, state, params)  # (jitted: one program, not one per op)
    assert not np.any(np.asarray(updates["aggregator"]["patch_embed"]["w"]))
    assert not np.any(np.asarray(updates["aggregator"]["camera_token"]))
    assert np.all(np.asarray(updates["head"]["kernel"]) < 0)
    # nothing frozen
    opt = train.make_optimizer(lr=1e-2, total_steps=10, frozen=())
    updates, _ = jax.jit(opt.update)(grads, opt.init(params), params)
    assert np.all(np.asarray(updates["aggregator"]["patch_embed"]["w"]) < 0)


# ------------------------------------------------------------------------------- train step
def test_train_step_compiles_once_reduces_loss_and_keeps_frozen_leaves(setup, monkeypatch):
    config, teacher, student, batch = setup
    steps = 50
    optimizer = train.make_optimizer(lr=4e-3, warmup_steps=5, total_steps=steps, weight_decay=0.05)
    opt_state = optimizer.init(student)
    step = train.make_train_step(config, optimizer)
    before = {k: np.asarray(v) for k, v in paths(student).items()}
    traces = count_calls(monkeypatch, train, "distillation_loss")  # called once per trace
    params, history = student, []
    for _ in range(steps):
        params, opt_state, metrics = step(params, opt_state, batch, teacher)
        history.append({k: float(v) for k, v in metrics.items()})
    assert traces["n"] == 1
    assert history[-1]["step"] == steps
    assert all(np.isfinite(list(m.values())).all() for m in history)
    first, last = history[0], history[-1]
    # the weighted total can go negative (-alpha log conf), so also check the confidence-free errors
    assert last["loss"] < 0.5 * first["loss"], (first["loss"], last["loss"])
    assert last["depth_l1"] < 0.5 * first["depth_l1"]
    assert last["camera_unweighted"] < 0.5 * first["camera_unweighted"]
    assert last["pmap_l1"] < first["pmap_l1"]
    after = paths(params)
    frozen = paths(train.freeze_mask(student))
    for name, x in after.items():
        if frozen[name]:
            np.testing.assert_array_equal(np.asarray(x), before[name], err_msg=name)
        elif name not in ZERO_GRAD_LEAVES:
            assert not np.array_equal(np.asarray(x), before[name]), f"{name} did not train"
