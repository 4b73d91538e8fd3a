"""Distil a small offline teacher into a small streaming student on the built-in synthetic scenes.

StreamVGGT's recipe (``xsv_jax.train``): the teacher is ``forward(causal=False)`` (offline
VGGT), the student ``forward(causal=True)`` (frame-causal, the streaming model's batch form),
the loss the reference's ``DistillLoss`` (camera Huber on the pose encoding, confidence-
weighted depth and point regressions with gradient / normal terms), AdamW with warm-up and
cosine decay, clipping at 1.0, the student's patch embed and special tokens frozen.

Both models are tiny random networks (no checkpoint needed), the student initialised with a
different seed (``--student-init teacher`` starts it from the teacher's weights instead, as
StreamVGGT does; the loss then starts at the causal-vs-offline gap). The batches cycle over
a few renderings of the synthetic scene (different seeds: colours, textures, object offsets),
all of one shape, so the train step compiles once. ``--stream`` trains the student through
``stream_scan`` with XStreamVGGT's pruned INT4 cache and a straight-through gradient.

Run (CPU, well under a minute for the defaults)::

    python examples/distill.py --steps 300

It prints the loss every ``--log-every`` steps: ``loss`` is the reference's weighted total
(it can become negative: the confidence regulariser ``-alpha log conf`` rewards confident
pixels), ``depth_l1`` / ``pmap_l1`` are the confidence-free scale-and-shift-aligned errors and
``camera`` the unweighted camera Huber loss.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import xsv_jax
from xsv_jax import scene, train
from xsv_jax.model.config import ModelConfig


def make_batches(num_scenes: int, frames: int, image_hw) -> list[dict]:
    """``num_scenes`` renderings of the synthetic scene, each ``{"images": [1, S, H, W, 3]}``."""
    return [
        {"images": jnp.asarray(scene.synthetic_scene(num_frames=frames, image_hw=image_hw, seed=s)["images"])[None]}
        for s in range(num_scenes)
    ]


def distill(
    steps: int = 300,
    lr: float = 1e-3,
    frames: int = 3,
    image_hw=(28, 42),
    scenes: int = 4,
    seed: int = 0,
    student_init: str = "random",
    stream: bool = False,
    log_every: int = 25,
    verbose: bool = True,
) -> list[dict]:
    """Runs the distillation; returns the metrics (floats) of every step."""
    config = ModelConfig.tiny(width=64, depth=1, camera_heads=2)
    # NumPy draws with the checkpoint's tree (xsv_jax.random_params): no compiled Flax init
    teacher = xsv_jax.random_params(config, seed)
    if student_init == "teacher":
        student = jax.tree.map(jnp.array, teacher)
    else:
        student = xsv_jax.random_params(config, seed + 1)
    batches = make_batches(scenes, frames, image_hw)
    optimizer = train.make_optimizer(lr=lr, warmup_steps=max(steps // 10, 1), total_steps=steps, weight_decay=0.05)
    opt_state = optimizer.init(student)
    cache = (
        xsv_jax.CacheConfig(max_tokens=2 * config.tokens_per_frame(image_hw), straight_through=True) if stream else None
    )
    step = train.make_train_step(config, optimizer, student_cache=cache)

    history = []
    t0 = time.time()
    for i in range(steps):
        student, opt_state, metrics = step(student, opt_state, batches[i % len(batches)], teacher)
        history.append({k: float(v) for k, v in metrics.items()})
        if i == 0:
            compile_s = time.time() - t0
            t0 = time.time()
        if verbose and (i % log_every == 0 or i == steps - 1):
            m = history[-1]
            print(
                f"step {i + 1:4d}  loss {m['loss']:9.4f}  depth_l1 {m['depth_l1']:.4f}  "
                f"pmap_l1 {m['pmap_l1']:.4f}  camera {m['camera_unweighted']:.4f}  "
                f"grad_norm {m['grad_norm']:9.2f}",
                flush=True,
            )
    if verbose:
        run_s = time.time() - t0
        first, last = history[0], history[-1]
        print(
            f"compile + first step {compile_s:.1f} s, {steps - 1} more steps {run_s:.1f} s "
            f"({1e3 * run_s / max(steps - 1, 1):.1f} ms/step)"
        )
        for key in ("loss", "depth_l1", "pmap_l1", "camera_unweighted"):
            print(f"  {key:18s} {first[key]:10.4f} -> {last[key]:10.4f}")
    return history


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--height", type=int, default=28)
    ap.add_argument("--width", type=int, default=42)
    ap.add_argument("--scenes", type=int, default=4, help="synthetic renderings to cycle over")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--student-init", choices=("random", "teacher"), default="random")
    ap.add_argument(
        "--stream",
        action="store_true",
        help="train the student through stream_scan (pruned INT4 cache, straight-through)",
    )
    ap.add_argument("--log-every", type=int, default=25)
    args = ap.parse_args(argv)
    np.set_printoptions(precision=4)
    distill(
        args.steps,
        args.lr,
        args.frames,
        (args.height, args.width),
        args.scenes,
        args.seed,
        args.student_init,
        args.stream,
        args.log_every,
    )


if __name__ == "__main__":
    main()
