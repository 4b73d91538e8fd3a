"""The accuracy-memory table on procedural scenes: every cache policy against exact ground truth.

``xsv-eval synthetic`` (:mod:`xsv_jax.cli.eval`) runs :func:`evaluate_synthetic`: for each
sequence length and held-out scene seed it renders one sequence of
:func:`xsv_jax.scene.procedural_scene` (trajectory ``revisit`` by default: the camera leaves
the first room and comes back to it, so a cache that forgot the first visit shows it; the
path runs once over the sequence), streams it through the model once per cache run
(:class:`SyntheticRun`: a benchmark policy of :mod:`xsv_jax.cli.bench` at a budget of whole
frames' tokens), and measures, per run:

* depth ``abs_rel`` and ``delta_1.25``: :func:`~xsv_jax.evaluation.metrics_depth.depth_metrics`
  with the video-depth benchmarks' per-sequence ``scale`` alignment;
* ``ate``, ``rpe_trans``, ``rpe_rot`` (degrees): :func:`~xsv_jax.evaluation.metrics_pose.pose_metrics`
  (Sim(3)-aligned camera centres, in the scene's metres), and ``ate_rel_path``, the ATE over
  the length of the ground-truth path;
* ``acc``, ``comp`` (and their medians): :func:`~xsv_jax.evaluation.metrics_recon.recon_metrics`
  on :data:`RECON_POINTS` pixels drawn (seed 0) from :data:`RECON_FRAMES` evenly spaced frames,
  after the reference's Umeyama + ICP alignment (:func:`~xsv_jax.evaluation.metrics_recon.align_reconstruction`);
* ``cache_bytes``: the cache in use after the last frame (:func:`xsv_jax.stream.cache_bytes_in_use`),
  and ``s_per_frame``: the median wall time of a step (``frames_per_step`` frames; one for
  ``infinite`` and ``ovggt``, whose layers share a budget planned frame by frame) after the
  first one, per frame.

The seeds start at :data:`SEED_START`, outside every range the shipped model was trained or
evaluated on (``docs/model_card.md``). The results are the mean over the seeds per run and
length (:func:`mean_rows`), printed by :func:`markdown_table`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional, Sequence

import numpy as np

from xsv_jax.evaluation.metrics_depth import depth_metrics
from xsv_jax.evaluation.metrics_pose import pose_metrics
from xsv_jax.evaluation.metrics_recon import align_reconstruction, recon_metrics
from xsv_jax.geometry import closed_form_inverse_se3_np

__all__ = [
    "BASELINE",
    "DEFAULT_BUDGETS",
    "DEFAULT_FRAMES",
    "METRIC_KEYS",
    "RECON_FRAMES",
    "RECON_POINTS",
    "SEED_START",
    "SyntheticRun",
    "default_runs",
    "evaluate_synthetic",
    "markdown_table",
    "mean_rows",
    "parse_run",
    "render_sequence",
    "sequence_metrics",
    "static_baseline",
    "stream_sequence",
]

#: held-out scene seeds start here (the shipped model trained on [0, 1024) and was evaluated on
#: [100000, 100004); the built-in scene of ``xsv-stream`` is 500000)
SEED_START = 200_000
DEFAULT_FRAMES = (300, 1000)
#: budgets, in frames' tokens, of the XStreamVGGT runs; the other bounded policies run at the middle one
DEFAULT_BUDGETS = (2, 4, 8)
#: the run name of :func:`static_baseline`'s rows
BASELINE = "constant depth, static camera"
RECON_FRAMES = 20
RECON_POINTS = 20_000
METRIC_KEYS = (
    "abs_rel",
    "delta_1.25",
    "ate",
    "ate_rel_path",
    "rpe_trans",
    "rpe_rot",
    "acc",
    "acc_med",
    "comp",
    "comp_med",
    "cache_bytes",
    "s_per_frame",
)


@dataclasses.dataclass(frozen=True)
class SyntheticRun:
    """One row of the table: ``policy`` is a benchmark policy name (``xsv_jax.cli.bench.POLICIES``:
    ``unbounded``, ``xstream_prune``, ``xstream_int4``, ...); ``budget_frames`` the budget in
    frames' tokens (None for ``unbounded``)."""

    policy: str
    budget_frames: Optional[int] = None

    @property
    def name(self) -> str:
        return self.policy if self.budget_frames is None else f"{self.policy}@{self.budget_frames}f"

    def cache(self, tokens_per_frame: int, pool_size: int = 16):
        """The run's :class:`xsv_jax.CacheConfig` for frames of ``tokens_per_frame`` tokens."""
        from xsv_jax.cli.bench import policy_cache

        budget = (self.budget_frames or 1) * tokens_per_frame
        return policy_cache(self.policy, budget, pool_size)


def parse_run(text: str) -> SyntheticRun:
    """``"unbounded"`` or ``"POLICY@Nf"`` (a budget of N frames' tokens) -> :class:`SyntheticRun`.
    Raises ValueError naming what is wrong."""
    from xsv_jax.cli.bench import POLICIES

    policy, _, budget = text.partition("@")
    if policy not in POLICIES:
        raise ValueError(f"run {text!r}: unknown policy {policy!r}; expected one of {', '.join(POLICIES)}")
    if policy == "unbounded":
        if budget:
            raise ValueError(f"run {text!r}: the unbounded cache takes no budget")
        return SyntheticRun("unbounded")
    if not budget.endswith("f") or not budget[:-1].isdigit() or int(budget[:-1]) < 1:
        raise ValueError(f"run {text!r}: give the budget in frames, e.g. {policy}@4f")
    return SyntheticRun(policy, int(budget[:-1]))


def default_runs(budgets: Sequence[int] = DEFAULT_BUDGETS) -> list[SyntheticRun]:
    """The unbounded cache; XStreamVGGT pruned and pruned + INT4 at every budget; every other
    bounded policy of the benchmark at the middle budget."""
    from xsv_jax.cli.bench import POLICIES

    runs = [SyntheticRun("unbounded")]
    runs += [SyntheticRun(p, b) for p in ("xstream_prune", "xstream_int4") for b in budgets]
    middle = sorted(budgets)[len(budgets) // 2]
    runs += [SyntheticRun(p, middle) for p in POLICIES if p not in ("unbounded", "xstream_prune", "xstream_int4")]
    return runs


def render_sequence(
    seed: int, frames: int, image_hw: tuple[int, int], trajectory: str = "revisit", span: Optional[int] = None
) -> dict:
    """The held-out sequence: :func:`xsv_jax.scene.procedural_scene`, the path run once over
    ``span`` frames (default ``frames``: the whole path in the sequence)."""
    from xsv_jax.scene import procedural_scene

    return procedural_scene(seed, frames, tuple(image_hw), trajectory=trajectory, span=span)


def stream_sequence(params, config, cache, images: np.ndarray, frames_per_step: int = 4) -> dict:
    """Streams ``images`` [S, H, W, 3] through the model, ``frames_per_step`` a call (one for a
    policy that plans each frame's budgets from the frame before: :func:`xsv_jax.stream.chunk_frames`).

    Returns:
      ``depth`` [S, H, W], ``extrinsic`` [S, 3, 4] (camera-from-world), ``points`` [S, H, W, 3]
      (NumPy), ``cache_bytes`` (in use after the last frame), ``s_per_frame`` (the median step
      after the first, per frame; None for a single step), ``frames_per_step`` (the frames of
      a call).
    """
    import jax
    import jax.numpy as jnp

    from xsv_jax.geometry import pose_encoding_to_extri_intri
    from xsv_jax.stream import cache_bytes_in_use, chunk_frames, init_state, stream_chunk

    frames_per_step = chunk_frames(cache.selector, frames_per_step)
    s, hw = len(images), tuple(images.shape[1:3])
    steps = -(-s // frames_per_step)
    state = init_state(config, cache, image_hw=hw, max_frames=steps * frames_per_step)
    parts, times = [], []
    for i in range(steps):
        chunk = images[i * frames_per_step : (i + 1) * frames_per_step]
        present = np.arange(frames_per_step) < len(chunk)
        if len(chunk) < frames_per_step:  # the last chunk, padded to the compiled size
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], frames_per_step - len(chunk), 0)])
        t0 = time.perf_counter()
        state, out = stream_chunk(params, state, jnp.asarray(chunk), present=jnp.asarray(present), config=config)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
        keep = slice(0, int(present.sum()))
        parts.append({k: np.asarray(out[k][keep]) for k in ("pose_enc", "depth", "world_points")})
    pred = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    extrinsic, _ = pose_encoding_to_extri_intri(jnp.asarray(pred["pose_enc"]), hw)
    return {
        "depth": pred["depth"][..., 0],
        "extrinsic": np.asarray(extrinsic),
        "points": pred["world_points"],
        "cache_bytes": int(cache_bytes_in_use(state)["total"]),
        "s_per_frame": float(np.median(times[1:]) / frames_per_step) if len(times) > 1 else None,
        "frames_per_step": frames_per_step,
    }


def sequence_metrics(pred: dict, seq: dict, *, poses: bool = True) -> dict:
    """The module docstring's metrics of one streamed sequence against its ground truth.

    Args:
      pred: ``depth`` [S, H, W], ``extrinsic`` [S, 3, 4], ``points`` [S, H, W, 3] (as
        :func:`stream_sequence` gives).
      seq: :func:`render_sequence`'s ``depth``, ``extrinsic``, ``points``.
      poses: False leaves the pose metrics out (NaN).
    """
    depth = depth_metrics(pred["depth"].astype(np.float64), seq["depth"].astype(np.float64), align="scale")
    nan = float("nan")
    pose = {"ate": nan, "rpe_trans": nan, "rpe_rot": nan}
    if poses:
        pose = pose_metrics(
            closed_form_inverse_se3_np(np.asarray(pred["extrinsic"], np.float64)),
            closed_form_inverse_se3_np(np.asarray(seq["extrinsic"], np.float64)),
        )
    gt_c2w = closed_form_inverse_se3_np(np.asarray(seq["extrinsic"], np.float64))
    path = float(np.sum(np.linalg.norm(np.diff(gt_c2w[:, :3, 3], axis=0), axis=-1)))
    s = len(seq["depth"])
    frames = np.unique(np.linspace(0, s - 1, min(s, RECON_FRAMES)).round().astype(int))
    p_pts = pred["points"][frames].reshape(-1, 3).astype(np.float64)
    g_pts = seq["points"][frames].reshape(-1, 3).astype(np.float64)
    ok = np.all(np.isfinite(p_pts), axis=-1) & np.all(np.isfinite(g_pts), axis=-1)
    pick = np.flatnonzero(ok)
    pick = np.sort(np.random.default_rng(0).choice(pick, size=min(RECON_POINTS, len(pick)), replace=False))
    aligned = align_reconstruction(p_pts[pick], g_pts[pick], threshold=0.1, umeyama_first=True)
    recon = recon_metrics(aligned, g_pts[pick])
    return {
        "abs_rel": float(depth["abs_rel"]),
        "delta_1.25": float(depth["delta_1.25"]),
        **{k: float(v) for k, v in pose.items()},
        "ate_rel_path": pose["ate"] / path if path > 0 else float("nan"),
        **{k: recon[k] for k in ("acc", "acc_med", "comp", "comp_med")},
    }


def static_baseline(seq: dict) -> dict:
    """The metrics of the prediction that sees nothing: one constant depth everywhere and a
    camera that never moves (every pose the first one), its points the constant depth along each
    pixel's ray. A Sim(3) alignment of a trajectory that does not move is undefined, so its
    ``ate`` is the best any static trajectory reaches after alignment (the RMS distance of the
    ground-truth centres from their mean) and its RPE the ground truth's own relative motion."""
    from xsv_jax.evaluation.metrics_pose import rotation_angle_deg

    s, h, w = seq["depth"].shape
    k = seq["intrinsic"][0].astype(np.float64)
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones((h, w))], axis=-1)
    pred = {
        "depth": np.ones((s, h, w)),
        "extrinsic": np.tile(np.eye(3, 4), (s, 1, 1)),
        "points": np.broadcast_to(rays, (s, h, w, 3)),
    }
    out = sequence_metrics(pred, seq, poses=False)
    gt = closed_form_inverse_se3_np(np.asarray(seq["extrinsic"], np.float64))
    centres = gt[:, :3, 3]
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    path = float(np.sum(np.linalg.norm(np.diff(centres, axis=0), axis=-1)))
    out["ate"] = float(np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, axis=1))))
    out["ate_rel_path"] = out["ate"] / path if path > 0 else float("nan")
    out["rpe_trans"] = float(np.sqrt(np.mean(np.sum(rel[:, :3, 3] ** 2, axis=1))))
    out["rpe_rot"] = float(np.sqrt(np.mean(rotation_angle_deg(rel[:, :3, :3]) ** 2)))
    return out


def evaluate_synthetic(
    params,
    config,
    runs: Sequence[SyntheticRun],
    *,
    frames: Sequence[int] = DEFAULT_FRAMES,
    seeds: int = 2,
    image_hw: tuple[int, int] = (112, 112),
    trajectory: str = "revisit",
    frames_per_step: int = 4,
    on_row: Optional[Callable[[dict], None]] = None,
    progress: bool = False,
    baseline: bool = True,
) -> list[dict]:
    """Every run on ``seeds`` held-out sequences of each length in ``frames``.

    Returns:
      one row per (length, seed, run): ``{"run", "policy", "budget_frames", "max_tokens",
      "frames", "seed", **metrics}`` (:data:`METRIC_KEYS`), led on each sequence by the
      :func:`static_baseline` row (run :data:`BASELINE`, no cache) unless ``baseline`` is False;
      ``on_row`` gets each as it is made.
    """
    from tqdm.auto import tqdm

    tokens = config.tokens_per_frame(tuple(image_hw))
    rows = []

    def add(run: str, policy: str, budget_frames, max_tokens, length: int, seed: int, metrics: dict, pred) -> None:
        row = {
            "run": run,
            "policy": policy,
            "budget_frames": budget_frames,
            "max_tokens": max_tokens,
            "frames": int(length),
            "seed": int(seed),
            **metrics,
            "cache_bytes": None if pred is None else pred["cache_bytes"],
            "s_per_frame": None if pred is None else pred["s_per_frame"],
        }
        rows.append(row)
        if on_row is not None:
            on_row(row)

    bar = tqdm(total=len(frames) * seeds * len(runs), disable=not progress, desc="xsv-eval synthetic")
    try:
        for length in frames:
            for seed in range(SEED_START, SEED_START + seeds):
                seq = render_sequence(seed, length, image_hw, trajectory)
                if baseline:
                    add(BASELINE, BASELINE, None, None, length, seed, static_baseline(seq), None)
                for run in runs:
                    cache = run.cache(tokens)
                    pred = stream_sequence(params, config, cache, seq["images"], frames_per_step)
                    max_tokens = None if run.budget_frames is None else cache.max_tokens
                    add(
                        run.name,
                        run.policy,
                        run.budget_frames,
                        max_tokens,
                        length,
                        seed,
                        sequence_metrics(pred, seq),
                        pred,
                    )
                    bar.update(1)
                del seq
    finally:
        bar.close()
    return rows


def mean_rows(rows: Sequence[dict]) -> list[dict]:
    """The mean of each metric over the seeds, per (run, frames), in the order first seen."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["run"], r["frames"]), []).append(r)
    out = []
    for (run, length), group in groups.items():
        row = {k: group[0][k] for k in ("run", "policy", "budget_frames", "max_tokens", "frames")}
        row["seeds"] = len(group)
        for k in METRIC_KEYS:
            values = [g[k] for g in group if g[k] is not None]
            row[k] = float(np.mean(values)) if values else None
        out.append(row)
    return out


def markdown_table(means: Sequence[dict]) -> str:
    """The table of :func:`mean_rows`, one block per sequence length, with each run's cache
    size and ATE / abs_rel relative to the unbounded run of that length (when it ran)."""

    def fmt(v, spec):
        return "-" if v is None else format(v, spec)

    lines = []
    for length in sorted({m["frames"] for m in means}):
        block = [m for m in means if m["frames"] == length]
        base = next((m for m in block if m["policy"] == "unbounded"), None)
        lines += [
            f"**{length} frames** (mean over {block[0]['seeds']} held-out scenes)",
            "",
            "| run | max tokens | abs_rel | δ<1.25 | ATE | ATE / path | RPE trans | RPE rot | Acc | Comp "
            "| cache | x smaller | abs_rel vs unb. | ATE vs unb. | s/frame |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for m in block:
            rel = {}
            for k in ("abs_rel", "ate"):
                rel[k] = None if base is None or not base[k] else 100 * (m[k] / base[k] - 1)
            smaller = None if base is None or not m["cache_bytes"] else base["cache_bytes"] / m["cache_bytes"]
            lines.append(
                f"| {m['run']} | {fmt(m['max_tokens'], 'd')} | {fmt(m['abs_rel'], '.4f')} | "
                f"{fmt(m['delta_1.25'] and 100 * m['delta_1.25'], '.1f')}% | {fmt(m['ate'], '.4f')} | "
                f"{fmt(m['ate_rel_path'] and 100 * m['ate_rel_path'], '.2f')}% | {fmt(m['rpe_trans'], '.4f')} | "
                f"{fmt(m['rpe_rot'], '.2f')} | {fmt(m['acc'], '.4f')} | {fmt(m['comp'], '.4f')} | "
                f"{'-' if m['cache_bytes'] is None else format(m['cache_bytes'] / 2**20, '.2f') + ' MiB'} | "
                f"{fmt(smaller, '.1f')} | "
                f"{fmt(rel['abs_rel'], '+.1f')}% | {fmt(rel['ate'], '+.1f')}% | {fmt(m['s_per_frame'], '.3f')} |"
            )
        lines.append("")
    return "\n".join(lines)
