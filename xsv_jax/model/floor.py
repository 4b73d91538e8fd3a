"""A step's floor on this host: its matrix products alone, each at the host's measured rate.

Every FLOP that :mod:`xsv_jax.model.flops` counts is a matrix product: the linear layers, the
attention's ``QK^T`` and ``AV`` (one product per head), the patch embedding and each
convolution of the DPT heads as the GEMM it is over its patches (outputs x ``k*k*c_in`` x
``c_out``; a stride-``k`` transposed convolution: inputs x ``c_in`` x ``k*k*c_out``).
:func:`step_products` lists one frame's products, each with how many times the step runs it
with operands of its own (24 blocks: 24 weight matrices); the sum of their FLOPs is
:func:`~xsv_jax.model.flops.flops_per_frame`'s total (tested).

:func:`measure` times each distinct shape once on this host: an XLA ``dot_general`` of that
shape (a ``k x k`` convolution also as the convolution itself, the faster of the two counting),
its second operand (the weights, the cached keys or values) cycled through copies of at least
:data:`COLD_BYTES` in all, so that it comes from memory as a step's does (a step reads 4.8 GB
of weights per frame; no cache holds them). :func:`floor_seconds` sums ``count x time``:
what the step would take if it did nothing but its products, each as fast as the host does that
product alone. One measured number per product holds both of its costs, the FLOPs at the
host's rate for that shape and the operand reads at the host's bandwidth.

Not in the floor, by design: norms, softmax, RoPE, activations, resizes, the cache's scoring,
selection, gathers and quantization. A step's time over its floor is what those and any waste
cost (``xsv-bench --floor`` prints the two side by side).

Under ``matmul_dtype="bfloat16"`` (:mod:`xsv_jax.model.precision`) the linear layers outside
:data:`~xsv_jax.model.precision.FLOAT32_MODULES` take bfloat16 operands; convolutions and
attention stay float32, as in the model: :func:`product_dtype`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import statistics
import time
from typing import Callable, Iterable, Optional, Sequence

from xsv_jax.model.config import DPTHeadConfig, ModelConfig
from xsv_jax.model.flops import FEATURES_2, POSE_DIM
from xsv_jax.model.heads.registry import HEADS

__all__ = [
    "COLD_BYTES",
    "Product",
    "floor_seconds",
    "measure",
    "product_dtype",
    "step_products",
]

#: Bytes of second operands each shape cycles through while timed: several times any CPU's
#: last-level cache, so each call reads its weights from memory.
COLD_BYTES = 256 << 20
#: Copies cycled at most (a tiny operand stays cache-resident whatever the count).
MAX_COPIES = 64


@dataclasses.dataclass(frozen=True)
class Product:
    """``count`` batched matrix products ``[batch, m, k] x [batch, k, n]`` of one step.

    ``kind``: ``"linear"`` (a dense layer, weights stored ``[n, k]``), ``"attention"`` (``QK^T``
    with keys stored ``[keys, head_dim]``, or ``AV`` with values ``[keys, head_dim]``: ``layout``
    says which) or ``"conv"`` (a convolution as a GEMM over its patches, kernel ``[k, n]``; a
    ``k x k`` one with ``k > 1`` also carries its ``spatial`` geometry). ``module``: the params
    subtree whose weights it reads (``"aggregator"``, DINO included, or a head's name).
    """

    batch: int
    m: int
    k: int
    n: int
    count: int
    kind: str
    module: str
    layout: str = "nt"  # "nt": the second operand stored [n, k]; "nn": stored [k, n]
    spatial: tuple = ()  # a k x k convolution's (h, w, k, stride) over its input map; () otherwise

    @property
    def shape(self) -> tuple:
        """What one measurement covers: ``(batch, m, k, n, layout, spatial)``."""
        return (self.batch, self.m, self.k, self.n, self.layout, self.spatial)

    @property
    def flops(self) -> float:
        """FLOPs of all ``count`` products (2 per multiply-add)."""
        return 2.0 * self.count * self.batch * self.m * self.k * self.n


def _block(tokens: int, keys: int, dim: int, hidden: int, heads: int, count: int, module: str) -> list[Product]:
    """A pre-LN block: qkv, proj, fc1, fc2, and attention's two products per head."""
    hd = dim // heads
    lin = lambda k, n: Product(1, tokens, k, n, count, "linear", module)  # noqa: E731
    return [
        lin(dim, 3 * dim),
        lin(dim, dim),
        lin(dim, hidden),
        lin(hidden, dim),
        Product(heads, tokens, hd, keys, count, "attention", module, "nt"),  # Q K^T
        Product(heads, tokens, keys, hd, count, "attention", module, "nn"),  # P V
    ]


def _conv(hw: tuple[int, int], kernel: int, c_in: int, c_out: int, module: str, stride: int = 1) -> Product:
    """A ``kernel x kernel`` convolution (odd kernel, padding ``kernel // 2``) over an input map
    ``hw``: the GEMM over its patches, and (``kernel > 1``) its geometry, to be timed as a
    convolution too."""
    h, w = hw
    pixels = ((h - 1) // stride + 1) * ((w - 1) // stride + 1)
    spatial = () if kernel == 1 and stride == 1 else (h, w, kernel, stride)
    return Product(1, pixels, kernel * kernel * c_in, c_out, 1, "conv", module, "nn", spatial)


def _dpt_products(head: DPTHeadConfig, image_hw: Sequence[int], module: str) -> list[Product]:
    """One DPT head's convolutions (the layers of :func:`~xsv_jax.model.flops.dpt_head_flops`)."""
    p = head.patch_size
    h, w = int(image_hw[0]) // p, int(image_hw[1]) // p
    oc, f = head.out_channels, head.features
    m1, m2, m3, m4 = (4 * h, 4 * w), (2 * h, 2 * w), (h, w), ((h - 1) // 2 + 1, (w - 1) // 2 + 1)
    conv = lambda hw, k, ci, co, stride=1: _conv(hw, k, ci, co, module, stride)  # noqa: E731
    out = [conv(m3, 1, head.dim_in, c) for c in oc]  # projects_k
    # the x4 and x2 transposed convolutions (kernel = stride): each input pixel gives k*k outputs
    out += [Product(1, h * w, oc[0], 16 * oc[0], 1, "conv", module, "nn")]
    out += [Product(1, h * w, oc[1], 4 * oc[1], 1, "conv", module, "nn")]
    out.append(conv(m3, 3, oc[3], oc[3], stride=2))  # 3x3 stride-2 conv, to m4
    out += [conv(m, 3, c, f) for m, c in zip((m1, m2, m3, m4), oc)]  # layer*_rn
    rcu = lambda m: [conv(m, 3, f, f), conv(m, 3, f, f)]  # noqa: E731
    out += rcu(m4) + [conv(m3, 1, f, f)]  # refinenet4
    for m, resized in ((m3, m2), (m2, m1), (m1, (8 * h, 8 * w))):  # refinenet3, 2, 1
        out += rcu(m) + rcu(m) + [conv(resized, 1, f, f)]
    half = f if head.feature_only else f // 2
    out.append(conv((8 * h, 8 * w), 3, f, half))  # output_conv1
    if not head.feature_only:
        full = (h * p // head.down_ratio, w * p // head.down_ratio)
        out += [conv(full, 3, half, FEATURES_2), conv(full, 1, FEATURES_2, head.output_dim)]
    return out


def _camera_products(config: ModelConfig, camera_keys: Optional[Sequence[int]], module: str) -> list[Product]:
    """The camera head's products (the layers of :func:`~xsv_jax.model.flops.camera_head_flops`)."""
    cam = config.camera_head
    keys = list(camera_keys) if camera_keys is not None else [j + 1 for j in range(cam.num_iterations)]
    if len(keys) != cam.num_iterations:
        raise ValueError(f"camera_keys needs {cam.num_iterations} entries (one per iteration), got {len(keys)}")
    d, iters = cam.dim_in, cam.num_iterations
    lin = lambda k, n: Product(1, 1, k, n, iters, "linear", module)  # noqa: E731
    out = [lin(POSE_DIM, d), lin(d, 3 * d), lin(d, d // 2), lin(d // 2, POSE_DIM)]  # embed, adaLN, branch
    for k in keys:
        out += _block(1, k, d, cam.mlp_hidden, cam.num_heads, cam.trunk_depth, module)
    return _merged(out)


def _merged(products: Iterable[Product]) -> list[Product]:
    """Products of one shape, kind and module counted once, in first-seen order."""
    counts: dict = {}
    for p in products:
        key = dataclasses.replace(p, count=0)
        counts[key] = counts.get(key, 0) + p.count
    return [dataclasses.replace(key, count=c) for key, c in counts.items()]


def step_products(
    config: ModelConfig, image_hw: Sequence[int], keys_attended: int, camera_keys: Optional[Sequence[int]] = None
) -> list[Product]:
    """The matrix products of one streamed frame (arguments as for
    :func:`~xsv_jax.model.flops.flops_per_frame`; ``keys_attended``: keys of each global layer)."""
    dino, agg = config.patch_embed, config.aggregator
    p = config.patch_size
    patches = (int(image_hw[0]) // p) * (int(image_hw[1]) // p)
    n = config.tokens_per_frame(image_hw)
    n_dino = patches + 1 + dino.num_register_tokens
    out = [Product(1, patches, p * p * 3, dino.embed_dim, 1, "conv", "aggregator", "nn")]  # DINO lives in it
    out += _block(n_dino, n_dino, dino.embed_dim, dino.mlp_hidden, dino.num_heads, dino.depth, "aggregator")
    out += _block(n, n, agg.embed_dim, agg.mlp_hidden, agg.num_heads, agg.depth, "aggregator")
    out += _block(n, int(keys_attended), agg.embed_dim, agg.mlp_hidden, agg.num_heads, agg.depth, "aggregator")
    for head in HEADS:  # the heads flops_per_frame counts, by kind
        cfg = getattr(config, head.name)
        if not head.flops or cfg is None:
            continue
        if head.kind == "camera":
            out += _camera_products(config, camera_keys, head.name)
        elif head.kind == "dense":
            out += _dpt_products(cfg, image_hw, head.name)
        else:
            raise NotImplementedError(f"no products for a head of kind {head.kind!r} ({head.name})")
    return _merged(out)


def product_dtype(product: Product, matmul_dtype: str = "float32") -> str:
    """The operand dtype of ``product`` in a model whose dense kernels are ``matmul_dtype``."""
    from xsv_jax.model.precision import FLOAT32_MODULES

    if matmul_dtype == "bfloat16" and product.kind == "linear" and product.module not in FLOAT32_MODULES:
        return "bfloat16"
    return "float32"


def _timed(call: Callable, *, reps: int, min_s: float) -> float:
    """Median seconds of ``call()`` (it blocks until done) after two warm-up calls."""
    call(), call()
    times, start = [], time.perf_counter()
    while len(times) < reps or (time.perf_counter() - start < min_s and len(times) < 200):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _check_shape(shape: tuple) -> None:
    ok = len(shape) == 6 and shape[4] in ("nt", "nn") and all(isinstance(x, int) and x >= 1 for x in shape[:4])
    spatial = shape[5] if ok else None
    ok = ok and (spatial == () or (len(spatial) == 4 and all(isinstance(x, int) and x >= 1 for x in spatial)))
    if not ok:
        raise ValueError(
            f"a shape is (batch, m, k, n, 'nt' or 'nn', () or (h, w, kernel, stride)) of positive sizes, got {shape!r}"
        )


def _operands(key, shape: tuple, dt, cold_bytes: int):
    """An input and the cycled copies of the second operand for ``shape``'s GEMM."""
    import jax

    batch, m, k, n, layout, _ = shape
    w_shape = (batch, n, k) if layout == "nt" else (batch, k, n)
    copies = max(2, min(MAX_COPIES, math.ceil(cold_bytes / (math.prod(w_shape) * dt.itemsize))))
    key, kx, *kw = jax.random.split(key, 2 + copies)
    return key, jax.random.normal(kx, (batch, m, k), dt), [jax.random.normal(kk, w_shape, dt) for kk in kw]


def _cycled(f, x, ws) -> Callable:
    turn = itertools.cycle(ws)
    return lambda: f(x, next(turn)).block_until_ready()


def measure(
    shapes: Iterable[tuple],
    dtype: str = "float32",
    *,
    reps: int = 10,
    min_s: float = 0.2,
    cold_bytes: int = COLD_BYTES,
    progress: bool = False,
) -> dict[tuple, float]:
    """Median seconds of one product of each shape (:attr:`Product.shape`) on this host.

    A shape is timed as an XLA ``dot_general`` (``layout`` "nt": the second operand stored
    ``[n, k]`` and both contracted on their last axis, as the dense layers; "nn": ``[k, n]``); one
    with a ``spatial`` geometry ``(h, w, kernel, stride)`` also as the convolution itself
    (``lax.conv_general_dilated``, NHWC / HWIO, padding ``kernel // 2``), and the faster of the
    two counts (XLA:CPU runs each form faster at some shapes; the model's :func:`~xsv_jax.model.
    heads.dpt.conv2d` picks between them).

    Args:
      shapes: ``(batch, m, k, n, layout, spatial)`` tuples; each is timed once.
      dtype: the operands' dtype (``"float32"`` or ``"bfloat16"``); the result is that dtype.
      reps, min_s: at least ``reps`` timed calls and ``min_s`` seconds (at most 200 calls).
      cold_bytes: the second operands cycled through, in bytes (see :data:`COLD_BYTES`).
      progress: a progress bar on stderr.
    """
    import sys

    import jax
    from tqdm import tqdm

    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    shapes = sorted(set(shapes))
    for shape in shapes:
        _check_shape(shape)
    dt = jax.numpy.dtype(dtype)
    out = {}
    key = jax.random.PRNGKey(0)
    for shape in tqdm(shapes, desc="floor", unit="shape", disable=not progress, file=sys.stderr):
        key, x, ws = _operands(key, shape, dt, cold_bytes)
        contract = 2 if shape[4] == "nt" else 1
        gemm = jax.jit(lambda x, w, c=contract: jax.lax.dot_general(x, w, (((2,), (c,)), ((0,), (0,)))))
        out[shape] = _timed(_cycled(gemm, x, ws), reps=reps, min_s=min_s)
        if shape[5]:
            h, w, kk, stride = shape[5]
            c_in, c_out = shape[2] // (kk * kk), shape[3]
            key, kc = jax.random.split(key)
            x = jax.random.normal(kc, (1, h, w, c_in), dt)
            kernels = [wi.reshape(kk, kk, c_in, c_out) for wi in ws]
            pad = ((kk // 2, kk // 2), (kk // 2, kk // 2))
            conv = jax.jit(
                lambda x, k, s=stride, pad=pad: jax.lax.conv_general_dilated(
                    x, k, (s, s), pad, dimension_numbers=("NHWC", "HWIO", "NHWC")
                )
            )
            out[shape] = min(out[shape], _timed(_cycled(conv, x, kernels), reps=reps, min_s=min_s))
    return out


def floor_seconds(products: Sequence[Product], seconds: dict, matmul_dtype: str = "float32") -> float:
    """The floor of a step: ``sum(count x time)`` over ``products``, each timed in its
    :func:`product_dtype` (``seconds``: dtype -> :func:`measure`'s result)."""
    return sum(p.count * seconds[product_dtype(p, matmul_dtype)][p.shape] for p in products)
