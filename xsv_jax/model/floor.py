"""A step's floor on this host: its matrix products alone, each at the host's measured rate.

Every FLOP that :mod:`xsv_jax.model.flops` counts is a matrix product: the linear layers, the
attention's ``QK^T`` and ``AV`` (one product per head), the patch embedding and each
convolution of the DPT heads as the GEMM it is over its patches (outputs x ``k*k*c_in`` x
``c_out``; a stride-``k`` transposed convolution: inputs x ``c_in`` x ``k*k*c_out``).
:func:`step_products` lists one frame's products, each with how many times the step runs it
with operands of its own (24 blocks: 24 weight matrices); the sum of their FLOPs is
:func:`~xsv_jax.model.flops.flops_per_frame`'s total (tested).

:func:`measure` times each distinct shape once on this host: an XLA ``dot_general`` of that
shape, its second operand (the weights, the cached keys or values) cycled through copies of at
least :data:`COLD_BYTES` in all, so that it comes from memory as a step's does (a step reads
4.8 GB of weights per frame; no cache holds them). :func:`floor_seconds` sums ``count x time``:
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
    says which) or ``"conv"`` (a convolution as a GEMM over patches). ``module``: the params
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

    @property
    def shape(self) -> tuple:
        """What one measurement covers."""
        return (self.batch, self.m, self.k, self.n, self.layout)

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


def _conv(pixels: int, kernel: int, c_in: int, c_out: int, module: str) -> Product:
    return Product(1, pixels, kernel * kernel * c_in, c_out, 1, "conv", module)


def _dpt_products(head: DPTHeadConfig, image_hw: Sequence[int], module: str) -> list[Product]:
    """One DPT head's convolutions as GEMMs (the layers of :func:`~xsv_jax.model.flops.dpt_head_flops`)."""
    p = head.patch_size
    h, w = int(image_hw[0]) // p, int(image_hw[1]) // p
    oc, f = head.out_channels, head.features
    s1, s2, s3, s4 = 16 * h * w, 4 * h * w, h * w, ((h - 1) // 2 + 1) * ((w - 1) // 2 + 1)  # s4: stride 2
    conv = lambda s, k, ci, co: _conv(s, k, ci, co, module)  # noqa: E731
    out = [conv(s3, 1, head.dim_in, c) for c in oc]  # projects_k
    # the x4 and x2 transposed convolutions: each input pixel gives k*k outputs
    out += [Product(1, s3, oc[0], 16 * oc[0], 1, "conv", module), Product(1, s3, oc[1], 4 * oc[1], 1, "conv", module)]
    out.append(conv(s4, 3, oc[3], oc[3]))  # 3x3 stride-2 conv
    out += [conv(s, 3, c, f) for s, c in zip((s1, s2, s3, s4), oc)]  # layer*_rn
    rcu = lambda s: [conv(s, 3, f, f), conv(s, 3, f, f)]  # noqa: E731
    out += rcu(s4) + [conv(s3, 1, f, f)]  # refinenet4
    for size, resized in ((s3, s2), (s2, s1), (s1, 4 * s1)):  # refinenet3, 2, 1
        out += rcu(size) + rcu(size) + [conv(resized, 1, f, f)]
    half = f if head.feature_only else f // 2
    out.append(conv(4 * s1, 3, f, half))  # output_conv1
    if not head.feature_only:
        full = (h * p // head.down_ratio) * (w * p // head.down_ratio)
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
    out = [Product(1, patches, p * p * 3, dino.embed_dim, 1, "conv", "aggregator")]  # DINO lives in it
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

    Args:
      shapes: ``(batch, m, k, n, layout)`` tuples; each is timed once.
      dtype: the operands' dtype (``"float32"`` or ``"bfloat16"``); the result is that dtype.
      reps, min_s: at least ``reps`` timed calls and ``min_s`` seconds (at most 200 calls).
      cold_bytes: the second operands cycled through, in bytes (see :data:`COLD_BYTES`).
      progress: a progress bar on stderr.
    """
    import sys

    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype must be 'float32' or 'bfloat16', got {dtype!r}")
    shapes = sorted(set(shapes))
    for shape in shapes:
        if len(shape) != 5 or shape[4] not in ("nt", "nn") or not all(int(x) >= 1 for x in shape[:4]):
            raise ValueError(f"a shape is (batch, m, k, n, 'nt' or 'nn') of positive sizes, got {shape!r}")
    dt = jnp.dtype(dtype)
    out = {}
    key = jax.random.PRNGKey(0)
    for shape in tqdm(shapes, desc="floor", unit="shape", disable=not progress, file=sys.stderr):
        batch, m, k, n, layout = shape
        w_shape = (batch, n, k) if layout == "nt" else (batch, k, n)
        copies = max(2, min(MAX_COPIES, math.ceil(cold_bytes / (math.prod(w_shape) * dt.itemsize))))
        key, kx, *kw = jax.random.split(key, 2 + copies)
        x = jax.random.normal(kx, (batch, m, k), dt)
        ws = [jax.random.normal(kk, w_shape, dt) for kk in kw]
        contract = 2 if layout == "nt" else 1
        f = jax.jit(lambda x, w, c=contract: jax.lax.dot_general(x, w, (((2,), (c,)), ((0,), (0,)))))
        turn = iter(range(1 << 62))
        out[shape] = _timed(lambda: f(x, ws[next(turn) % copies]).block_until_ready(), reps=reps, min_s=min_s)
    return out


def floor_seconds(products: Sequence[Product], seconds: dict, matmul_dtype: str = "float32") -> float:
    """The floor of a step: ``sum(count x time)`` over ``products``, each timed in its
    :func:`product_dtype` (``seconds``: dtype -> :func:`measure`'s result)."""
    return sum(p.count * seconds[product_dtype(p, matmul_dtype)][p.shape] for p in products)
