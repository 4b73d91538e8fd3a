"""Training from ground truth on procedural scenes: the config, the data, the loop, checkpoints.

``xsv-train CONFIG`` (:mod:`xsv_jax.cli.train`) runs :func:`run` on a config file read by
:func:`load_config` (TOML or JSON; every key is checked, unknown keys are refused; the keys are in
``docs/training.md``). The pieces:

* :class:`TrainConfig`: the run (architecture, data, optimizer, schedule of evaluations and
  checkpoints, output folder, seed), frozen and comparable (:meth:`TrainConfig.to_dict`).
* Data: the batch of step ``n`` is drawn from ``numpy.random.default_rng([seed, n])``: ``batch``
  scene seeds from the training range, each one sequence of ``frames`` frames of
  :func:`xsv_jax.scene.procedural_scene` (exact depth, points and cameras). A batch depends only
  on the config and the step (:func:`batch_seeds`, :func:`make_batch`), so the data position of
  a run is its step and a resumed run draws the same batches as an uninterrupted one.
* Loss and optimizer: :func:`xsv_jax.train.supervised_loss` (the reference's camera, depth and
  point terms with confidence, against the ground truth) and :func:`xsv_jax.train.make_optimizer`
  (AdamW through optax, warm-up and cosine decay, clipping, the freeze list).
* Evaluation (:func:`evaluate`) on the held-out seeds, every ``eval_every`` steps and at the end:
  the loss terms, depth ``abs_rel`` and ``delta_1.25`` after the video-depth ``scale``
  alignment (:func:`xsv_jax.evaluation.metrics_depth.depth_metrics`) and ATE / RPE after a
  Sim(3) alignment (:func:`xsv_jax.evaluation.metrics_pose.pose_metrics`).
* Output under ``output_dir``: ``config.json`` (the run's config), ``metrics.jsonl`` (one JSON
  object a line: ``{"split": "train", "step", "loss", ...}`` every step and ``{"split":
  "eval", ...}`` at each evaluation), ``curves.png`` (matplotlib, when installed) and
  ``checkpoints/<step>/`` (orbax; the last ``keep_checkpoints``).
* Exact resume: :func:`run` on an ``output_dir`` that holds checkpoints restores the newest one
  (params, optimizer state, step; the data position and every random draw follow from the seed
  and the step) and goes on from there; the metrics log is cut back to that step first. The run
  has no other randomness (no dropout), so on one machine the resumed run's losses and params
  equal the uninterrupted run's bit for bit. A config that differs from the one the run started
  with, or a checkpoint that cannot be read, is a :class:`TrainError`.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import math
import pathlib
import time
from typing import Any, Callable, Optional

import numpy as np

__all__ = [
    "CHECKPOINTS",
    "CONFIG_FILE",
    "CURVES_FILE",
    "TRAINING_FILE",
    "METRICS_FILE",
    "PRESETS",
    "TrainConfig",
    "TrainError",
    "batch_seeds",
    "evaluate",
    "export_model",
    "load_config",
    "make_batch",
    "model_config",
    "parse_config",
    "plot_curves",
    "read_metrics",
    "run",
    "scene_path",
]

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "curves.png"
CHECKPOINTS = "checkpoints"
#: what :func:`export_model` writes beside ``config.json`` and ``params.safetensors``
TRAINING_FILE = "training.json"
PRESETS = ("tiny", "released")
_MAX_CONFIG_BYTES = 1 << 20


class TrainError(ValueError):
    """A bad config, or an output folder the run cannot start or resume from (one-line message)."""


# ----------------------------------------------------------------------------------- config
@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run; the fields are the config file's keys (``docs/training.md``).

    ``model_*``: the architecture (``preset`` ``"tiny"``: ``ModelConfig.tiny(width, depth,
    camera_heads)``; ``"released"``: ``ModelConfig()``), then ``model_overrides``, sections of
    :meth:`xsv_jax.ModelConfig.to_dict` merged over the preset. ``image_size`` (H, W), ``frames``
    (S) and ``batch`` (B) give the batch ``[B, S, H, W, 3]``; ``train_seeds`` and ``eval_seeds``
    are half-open ranges ``[first, stop)`` of scene seeds (disjoint).
    """

    output_dir: str
    seed: int = 0
    model_preset: str = "tiny"
    model_width: int = 64
    model_depth: int = 2
    model_camera_heads: int = 2
    model_overrides: Any = ()  # a sorted tuple of (section, ((key, value), ...)) pairs
    image_size: tuple = (56, 56)
    frames: int = 4
    batch: int = 1
    train_seeds: tuple = (0, 1024)
    eval_seeds: tuple = (100000, 100004)
    trajectories: tuple = ("walk", "orbit", "handheld")
    spans: tuple = (1,)
    rooms: Optional[int] = None
    cache_scenes: int = 256
    steps: int = 1000
    lr: float = 1e-3
    min_lr: float = 1e-6
    warmup_steps: int = 50
    weight_decay: float = 0.05
    clip_norm: float = 1.0
    freeze: tuple = ()
    eval_every: int = 100
    checkpoint_every: int = 100
    keep_checkpoints: int = 3

    def to_dict(self) -> dict:
        """The config as the file's nested tables (JSON-able; ``output_dir`` included)."""
        overrides = {sec: {k: _thaw(v) for k, v in items} for sec, items in self.model_overrides}
        return {
            "output_dir": self.output_dir,
            "seed": self.seed,
            "model": {
                "preset": self.model_preset,
                "width": self.model_width,
                "depth": self.model_depth,
                "camera_heads": self.model_camera_heads,
                "overrides": overrides,
            },
            "data": {
                "image_size": list(self.image_size),
                "frames": self.frames,
                "batch": self.batch,
                "train_seeds": list(self.train_seeds),
                "eval_seeds": list(self.eval_seeds),
                "trajectories": list(self.trajectories),
                "spans": list(self.spans),
                "rooms": self.rooms,
                "cache_scenes": self.cache_scenes,
            },
            "optim": {
                "steps": self.steps,
                "lr": self.lr,
                "min_lr": self.min_lr,
                "warmup_steps": self.warmup_steps,
                "weight_decay": self.weight_decay,
                "clip_norm": self.clip_norm,
                "freeze": list(self.freeze),
            },
            "run": {
                "eval_every": self.eval_every,
                "checkpoint_every": self.checkpoint_every,
                "keep_checkpoints": self.keep_checkpoints,
            },
        }


def _fail(key: str, message: str) -> None:
    raise TrainError(f"config key {key}: {message}")


def _short(v: Any) -> str:
    text = json.dumps(v) if isinstance(v, (str, list, dict, bool)) or v is None else repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _int(table: dict, key: str, where: str, lo: int, hi: int = 1 << 40) -> int:
    v = table[key]
    if not _is_int(v) or not lo <= v <= hi:
        _fail(f"{where}{key}", f"must be an integer in [{lo}, {hi}], got {_short(v)}")
    return v


def _number(table: dict, key: str, where: str, lo: float, hi: float, lo_open: bool = False) -> float:
    v = table[key]
    ok = (_is_int(v) or isinstance(v, float)) and math.isfinite(v) and (lo < v if lo_open else lo <= v) and v <= hi
    if not ok:
        bound = f"({lo:g}, {hi:g}]" if lo_open else f"[{lo:g}, {hi:g}]"
        _fail(f"{where}{key}", f"must be a number in {bound}, got {_short(v)}")
    return float(v)


def _seed_range(table: dict, key: str, where: str) -> tuple:
    v = table[key]
    if not (isinstance(v, list) and len(v) == 2 and all(_is_int(x) and x >= 0 for x in v) and v[0] < v[1]):
        _fail(f"{where}{key}", f"must be [first, stop) with 0 <= first < stop, got {_short(v)}")
    return tuple(v)


def _table(d: dict, name: str, known: dict, where: str = "") -> dict:
    """``d[name]`` (a table) with the defaults of ``known`` filled in; unknown keys refused."""
    sub = d.get(name, {})
    if not isinstance(sub, dict):
        _fail(f"{where}{name}", f"must be a table, got {_short(sub)}")
    for key in sub:
        if key not in known:
            _fail(f"{where}{name}.{key}", f"unknown key; known keys of [{where}{name}]: {', '.join(known)}")
    return {**known, **sub}


_TOP = ("output_dir", "seed", "model", "data", "optim", "run")


def parse_config(d: dict, *, output_dir: Optional[str] = None) -> TrainConfig:
    """A :class:`TrainConfig` from the config file's tables (the keys of :meth:`TrainConfig.to_dict`).

    Every key is checked (type, range, the two seed ranges disjoint, the model built) and unknown
    keys are refused; ``output_dir`` (when given) replaces the file's. Raises :class:`TrainError`
    with a one-line message naming the key.
    """
    if not isinstance(d, dict):
        raise TrainError(f"a training config must be a table of keys, got {_short(d)}")
    for key in d:
        if key not in _TOP:
            _fail(str(key), f"unknown key; known top-level keys: {', '.join(_TOP)}")
    defaults = TrainConfig(output_dir="").to_dict()
    out = output_dir if output_dir is not None else d.get("output_dir")
    if not isinstance(out, str) or not out.strip():
        _fail("output_dir", f"must be a non-empty string (the run's folder), got {_short(out)}")
    if "seed" in d:
        _int(d, "seed", "", 0, 2**31 - 1)
    model = _table(d, "model", defaults["model"])
    data = _table(d, "data", defaults["data"])
    optim = _table(d, "optim", defaults["optim"])
    sched = _table(d, "run", defaults["run"])

    if model["preset"] not in PRESETS:
        _fail("model.preset", f"must be one of {', '.join(PRESETS)}, got {_short(model['preset'])}")
    width = _int(model, "width", "model.", 1, 4096)
    if model["preset"] == "tiny" and width % 64 and width not in (16, 32):
        _fail("model.width", f"must be 16, 32 or a multiple of 64 (heads of 64 channels), got {width}")
    _int(model, "depth", "model.", 1, 64)
    _int(model, "camera_heads", "model.", 1, 64)
    if not isinstance(model["overrides"], dict) or not all(isinstance(v, dict) for v in model["overrides"].values()):
        _fail("model.overrides", f"must be a table of model config sections, got {_short(model['overrides'])}")
    overrides = tuple(sorted((sec, tuple(sorted(items.items()))) for sec, items in model["overrides"].items()))
    try:
        overrides = _freeze(overrides)
    except TypeError:
        _fail("model.overrides", "values must be numbers, strings, booleans or lists of them")

    hw = data["image_size"]
    if not (isinstance(hw, list) and len(hw) == 2 and all(_is_int(x) and 14 <= x <= 4096 and x % 14 == 0 for x in hw)):
        _fail("data.image_size", f"must be [H, W], positive multiples of 14, got {_short(hw)}")
    frames = _int(data, "frames", "data.", 2, 1024)
    _int(data, "batch", "data.", 1, 4096)
    train_seeds = _seed_range(data, "train_seeds", "data.")
    eval_seeds = _seed_range(data, "eval_seeds", "data.")
    if train_seeds[0] < eval_seeds[1] and eval_seeds[0] < train_seeds[1]:
        _fail(
            "data.eval_seeds",
            f"{list(eval_seeds)} overlaps data.train_seeds {list(train_seeds)}: the held-out scenes must be disjoint",
        )
    from xsv_jax.scene import TRAJECTORIES

    trajs = data["trajectories"]
    if not (isinstance(trajs, list) and trajs and all(t in TRAJECTORIES for t in trajs)):
        _fail("data.trajectories", f"must be a non-empty list of {', '.join(TRAJECTORIES)}, got {_short(trajs)}")
    spans = data["spans"]
    if not (isinstance(spans, list) and spans and all(_is_int(m) and 1 <= m <= 1024 for m in spans)):
        _fail("data.spans", f"must be a non-empty list of whole numbers in [1, 1024], got {_short(spans)}")
    if data["rooms"] is not None:
        rooms = _int(data, "rooms", "data.", 1, 3)
        if rooms < 2 and "revisit" in trajs:
            _fail("data.rooms", "the revisit trajectory needs rooms >= 2")
    _int(data, "cache_scenes", "data.", 0, 1 << 20)

    steps = _int(optim, "steps", "optim.", 1, 10**9)
    _number(optim, "lr", "optim.", 0.0, 10.0, lo_open=True)
    _number(optim, "min_lr", "optim.", 0.0, 10.0)
    _int(optim, "warmup_steps", "optim.", 0, steps - 1)
    _number(optim, "weight_decay", "optim.", 0.0, 10.0)
    _number(optim, "clip_norm", "optim.", 0.0, 1e9, lo_open=True)
    freeze = optim["freeze"]
    if not (isinstance(freeze, list) and all(isinstance(p, str) and p.strip("/") for p in freeze)):
        _fail(
            "optim.freeze", f"must be a list of parameter paths such as 'aggregator/patch_embed', got {_short(freeze)}"
        )
    for key in ("eval_every", "checkpoint_every"):
        _int(sched, key, "run.", 1, 10**9)
    _int(sched, "keep_checkpoints", "run.", 1, 10**6)

    cfg = TrainConfig(
        output_dir=out,
        seed=d.get("seed", 0),
        model_preset=model["preset"],
        model_width=width,
        model_depth=model["depth"],
        model_camera_heads=model["camera_heads"],
        model_overrides=overrides,
        image_size=tuple(hw),
        frames=frames,
        batch=data["batch"],
        train_seeds=train_seeds,
        eval_seeds=eval_seeds,
        trajectories=tuple(trajs),
        spans=tuple(spans),
        rooms=data["rooms"],
        cache_scenes=data["cache_scenes"],
        steps=steps,
        lr=float(optim["lr"]),
        min_lr=float(optim["min_lr"]),
        warmup_steps=optim["warmup_steps"],
        weight_decay=float(optim["weight_decay"]),
        clip_norm=float(optim["clip_norm"]),
        freeze=tuple(p.strip("/") for p in freeze),
        eval_every=sched["eval_every"],
        checkpoint_every=sched["checkpoint_every"],
        keep_checkpoints=sched["keep_checkpoints"],
    )
    model_config(cfg)  # the architecture builds (its own checks, named under model.)
    return cfg


def _freeze(v):
    """Lists -> tuples, recursively (hashable); other types than scalars raise TypeError."""
    if isinstance(v, (list, tuple)):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    raise TypeError(type(v).__name__)


def _thaw(v):
    return [_thaw(x) for x in v] if isinstance(v, tuple) else v


@functools.lru_cache(maxsize=32)
def model_config(cfg: TrainConfig):
    """The :class:`xsv_jax.ModelConfig` of ``cfg`` (the preset, then the overrides). Raises
    :class:`TrainError` naming ``model.overrides`` when the model refuses them."""
    from xsv_jax.model.config import ModelConfig

    if cfg.model_preset == "released":
        base = ModelConfig()
    else:
        base = ModelConfig.tiny(width=cfg.model_width, depth=cfg.model_depth, camera_heads=cfg.model_camera_heads)
    if not cfg.model_overrides:
        return base
    d = base.to_dict()
    for section, items in cfg.model_overrides:
        if section not in d:
            _fail(f"model.overrides.{section}", f"unknown model config section; known: {', '.join(d)}")
        if d[section] is None:
            _fail(f"model.overrides.{section}", "this head is not part of the preset")
        for key, value in items:
            if key not in d[section]:
                _fail(f"model.overrides.{section}.{key}", f"unknown key; known: {', '.join(d[section])}")
            d[section][key] = _thaw(value)
    try:
        return ModelConfig.from_dict(d)
    except ValueError as err:
        raise TrainError(f"config key model.overrides: {err}") from None


def load_config(path, *, output_dir: Optional[str] = None) -> TrainConfig:
    """Reads and checks a config file: TOML (``.toml``; Python >= 3.11 or the ``tomli``
    package) or JSON (any other name). Raises :class:`TrainError` (one line) for a missing,
    unreadable or bad file; ``output_dir`` overrides the file's."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise TrainError(f"config file {path} does not exist" if not p.exists() else f"{path} is not a file")
    if p.stat().st_size > _MAX_CONFIG_BYTES:
        raise TrainError(f"config file {path} is larger than {_MAX_CONFIG_BYTES} bytes")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise TrainError(f"config file {path} cannot be read: {err}") from None
    if p.suffix.lower() == ".toml":
        try:
            import tomllib
        except ImportError:  # Python 3.10
            try:
                import tomli as tomllib
            except ImportError:
                raise TrainError("TOML configs need Python >= 3.11 or the tomli package; or write it as JSON") from None
        try:
            d = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise TrainError(f"config file {path} is not valid TOML: {str(err).splitlines()[0]}") from None
    else:
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as err:
            raise TrainError(f"config file {path} is not valid JSON: {err}") from None
    return parse_config(d, output_dir=output_dir)


# ------------------------------------------------------------------------------------- data
def batch_seeds(cfg: TrainConfig, step: int) -> list:
    """The scene seeds of the batch of step ``step`` (0-based): ``batch`` draws from
    ``numpy.random.default_rng([seed, step])`` over ``train_seeds`` (with replacement)."""
    rng = np.random.default_rng([cfg.seed, step])
    return [int(s) for s in rng.integers(cfg.train_seeds[0], cfg.train_seeds[1], size=cfg.batch)]


def scene_path(cfg: TrainConfig, seed: int) -> tuple:
    """``(trajectory, span)`` of scene ``seed``'s sequence: ``trajectories[seed % T]``, and the
    path run once over ``frames * spans[(seed // T) % len(spans)]`` frames, of which the
    sequence is the first ``frames`` (a multiplier of 1: the whole path in the sequence; larger
    ones: the smaller motions of a longer video)."""
    n = len(cfg.trajectories)
    return cfg.trajectories[seed % n], cfg.frames * cfg.spans[(seed // n) % len(cfg.spans)]


class _Scenes:
    """Rendered sequences by scene seed (:func:`xsv_jax.scene.procedural_scene`), the last
    ``cache_scenes`` kept in memory."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self._cache: collections.OrderedDict = collections.OrderedDict()

    def __call__(self, seed: int) -> dict:
        if seed in self._cache:
            self._cache.move_to_end(seed)
            return self._cache[seed]
        from xsv_jax.scene import procedural_scene

        cfg = self.cfg
        traj, span = scene_path(cfg, seed)
        seq = procedural_scene(seed, cfg.frames, tuple(cfg.image_size), trajectory=traj, rooms=cfg.rooms, span=span)
        if cfg.cache_scenes:
            self._cache[seed] = seq
            while len(self._cache) > cfg.cache_scenes:
                self._cache.popitem(last=False)
        return seq


def make_batch(cfg: TrainConfig, seeds, scenes: Optional[Callable] = None) -> dict:
    """The batch of the scene ``seeds``: the keys of :func:`xsv_jax.scene.procedural_scene` with
    a leading batch axis (``images`` ``[B, S, H, W, 3]``, ``depth`` ``[B, S, H, W]``, ``points``
    ``[B, S, H, W, 3]``, ``extrinsic`` ``[B, S, 3, 4]``, ``intrinsic`` ``[B, S, 3, 3]``), NumPy."""
    scenes = scenes or _Scenes(cfg)
    seqs = [scenes(s) for s in seeds]
    return {k: np.stack([s[k] for s in seqs]) for k in seqs[0]}


# ---------------------------------------------------------------------------------- programs
@functools.lru_cache(maxsize=8)
def _programs(mcfg, lr, min_lr, warmup, steps, weight_decay, clip_norm, freeze):
    """(optimizer, jitted train step, jitted eval function), shared by the runs of a process
    with the same model and optimizer (each compiles once per shape)."""
    import jax

    from xsv_jax import train
    from xsv_jax.model import network

    optimizer = train.make_optimizer(
        lr=lr,
        warmup_steps=warmup,
        total_steps=steps,
        weight_decay=weight_decay,
        min_lr=min_lr,
        clip_norm=clip_norm,
        frozen=freeze,
    )
    step = train.make_supervised_train_step(mcfg, optimizer, frozen=freeze)

    def eval_fn(params, batch):
        out = network.forward_batched(params, batch["images"], None, config=mcfg, causal=True)
        out = {k: v.astype("float32") for k, v in out.items()}
        target, valid = train.ground_truth_targets(batch)
        _, aux = train.loss_terms(out, target, valid, align=False)
        return {"depth": out["depth"][..., 0], "pose_enc": out["pose_enc"]}, aux

    return optimizer, step, jax.jit(eval_fn)


def _programs_of(cfg: TrainConfig):
    return _programs(
        model_config(cfg),
        cfg.lr,
        cfg.min_lr,
        cfg.warmup_steps,
        cfg.steps,
        cfg.weight_decay,
        cfg.clip_norm,
        cfg.freeze,
    )


_EVAL_TERMS = ("total", "camera_unweighted", "depth_l1", "pmap_l1")


def evaluate(cfg: TrainConfig, params, scenes: Optional[Callable] = None) -> dict:
    """Metrics of ``params`` on the held-out scenes ``eval_seeds`` (one sequence at a time).

    Returns:
      ``{"loss", "camera_unweighted", "depth_l1", "pmap_l1"}`` (the loss terms, mean over the
      sequences), ``abs_rel``, ``delta_1.25`` (depth after the per-sequence ``scale`` alignment,
      pixel-weighted over the sequences), ``ate``, ``rpe_trans``, ``rpe_rot`` (mean over the
      sequences; ATE in the scenes' metres after a Sim(3) alignment). Floats.
    """
    import jax.numpy as jnp

    from xsv_jax.evaluation.metrics_depth import depth_metrics, weighted_mean_metrics
    from xsv_jax.evaluation.metrics_pose import pose_metrics
    from xsv_jax.geometry import closed_form_inverse_se3_np, pose_encoding_to_extri_intri

    _, _, eval_fn = _programs_of(cfg)
    scenes = scenes or _Scenes(cfg)
    terms, depth, pose = [], [], []
    for seed in range(*cfg.eval_seeds):
        batch = make_batch(cfg, [seed], scenes)
        out, aux = eval_fn(params, {k: jnp.asarray(v) for k, v in batch.items()})
        terms.append({k: float(aux[k]) for k in _EVAL_TERMS})
        depth.append(depth_metrics(np.asarray(out["depth"][0]), batch["depth"][0], align="scale"))
        extrinsic, _ = pose_encoding_to_extri_intri(out["pose_enc"][0], tuple(cfg.image_size))
        pose.append(
            pose_metrics(
                closed_form_inverse_se3_np(np.asarray(extrinsic, np.float64)),
                closed_form_inverse_se3_np(batch["extrinsic"][0].astype(np.float64)),
            )
        )
    mean_depth = weighted_mean_metrics(depth)
    result = {("loss" if k == "total" else k): float(np.mean([t[k] for t in terms])) for k in _EVAL_TERMS}
    result.update({k: float(mean_depth[k]) for k in ("abs_rel", "delta_1.25")})
    result.update({k: float(np.mean([p[k] for p in pose])) for k in ("ate", "rpe_trans", "rpe_rot")})
    return result


# ------------------------------------------------------------------------------ checkpoints
def _manager(out: pathlib.Path, keep: int):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager((out / CHECKPOINTS).absolute(), options=options)


def _state_leaves(params, opt_state) -> dict:
    import jax

    return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves((params, opt_state)))}


def _save(manager, step: int, params, opt_state, cfg: TrainConfig) -> None:
    import orbax.checkpoint as ocp

    meta = {"step": step, "data_position": step, "seed": cfg.seed, "format": 1}
    manager.save(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave(_state_leaves(params, opt_state)), meta=ocp.args.JsonSave(meta)
        ),
    )


def _restore(manager, step: int, params, opt_state, cfg: TrainConfig):
    """(params, opt_state) of checkpoint ``step``, into the structure of the given ones."""
    import jax
    import orbax.checkpoint as ocp

    template = _state_leaves(params, opt_state)
    abstract = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in template.items()}
    where = f"checkpoint {step} in {manager.directory}"
    try:
        got = manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
        )
    except Exception as err:  # orbax / tensorstore raise many kinds
        text = str(err).strip().splitlines()
        raise TrainError(
            f"{where} cannot be read ({text[0][:200] if text else type(err).__name__}); "
            "delete it to resume from an earlier one"
        ) from None
    meta, state = got["meta"], got["state"]
    if not isinstance(meta, dict) or meta.get("step") != step or meta.get("seed") != cfg.seed:
        raise TrainError(f"{where} does not belong to this run (its metadata: {_short(meta)})")
    if set(state) != set(template) or any(
        state[k].shape != template[k].shape or state[k].dtype != template[k].dtype for k in template
    ):
        raise TrainError(f"{where} holds another model's or optimizer's arrays")
    treedef = jax.tree.structure((params, opt_state))
    # through NumPy: uncommitted arrays on the default device, as a fresh start's, so the train
    # step's compiled program is the one of the uninterrupted run (a committed input recompiles)
    return jax.tree.unflatten(treedef, [jax.numpy.asarray(np.asarray(state[k])) for k in sorted(state)])


# ------------------------------------------------------------------------------------- logs
def read_metrics(path) -> list:
    """The records of a ``metrics.jsonl`` (a torn last line, from a killed run, is dropped)."""
    p = pathlib.Path(path)
    if not p.exists():
        return []
    records = []
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return records


def plot_curves(records: list, path) -> bool:
    """Writes the loss and metric curves of ``records`` (:func:`read_metrics`) as a PNG: the
    train and eval loss, depth ``abs_rel`` / ``delta_1.25`` and ATE against the step. Returns
    False (writing nothing) when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    train_r = [r for r in records if r.get("split") == "train"]
    eval_r = [r for r in records if r.get("split") == "eval"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    ax = axes[0]
    ax.plot([r["step"] for r in train_r], [r["loss"] for r in train_r], lw=0.8, label="train loss")
    if eval_r:
        ax.plot([r["step"] for r in eval_r], [r["loss"] for r in eval_r], "o-", ms=3, label="eval loss")
    ax.set_xlabel("step")
    ax.set_title("loss")
    ax.legend()
    for ax, keys, title in (
        (axes[1], ("abs_rel", "delta_1.25"), "eval depth"),
        (axes[2], ("ate",), "eval pose: ATE"),
    ):
        for k in keys:
            ax.plot([r["step"] for r in eval_r], [r[k] for r in eval_r], "o-", ms=3, label=k)
        ax.set_xlabel("step")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def _check_same_config(out: pathlib.Path, cfg: TrainConfig) -> None:
    """Refuses a config that differs from the one of ``out/config.json`` (``output_dir`` aside)."""
    path = out / CONFIG_FILE
    try:
        saved = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise TrainError(f"{path} cannot be read ({err}); the run cannot be resumed") from None
    now = cfg.to_dict()

    def diff(a, b, where=""):
        if isinstance(a, dict) and isinstance(b, dict):
            for k in list(a) + [k for k in b if k not in a]:
                if k == "output_dir" and not where:
                    continue
                found = diff(a.get(k), b.get(k), f"{where}{k}.")
                if found:
                    return found
            return None
        return None if a == b else (where.rstrip("."), a, b)

    found = diff(saved, now)
    if found:
        key, was, is_ = found
        raise TrainError(
            f"the config differs from the one the run in {out} started with: {key} was {_short(was)}, "
            f"is {_short(is_)} (use another output_dir for a new run)"
        )


# ------------------------------------------------------------------------------------- loop
_TRAIN_KEYS = ("loss", "camera", "depth", "pmap", "camera_unweighted", "depth_l1", "pmap_l1", "grad_norm")


def run(
    cfg: TrainConfig,
    *,
    progress: bool = True,
    on_step: Optional[Callable[[int, dict], None]] = None,
    log: Callable[[str], None] = lambda message: None,
) -> dict:
    """Trains (or resumes) the run of ``cfg`` to ``cfg.steps`` steps.

    Args:
      cfg: the run.
      progress: a tqdm progress bar with the loss.
      on_step: called as ``on_step(step, record)`` after each step is logged (1-based step;
        an exception it raises stops the run there, as a kill would: nothing more is written).
      log: receives one-line messages (resumed from, evaluations, checkpoints, timing).

    Returns:
      ``{"params", "opt_state", "step", "records", "resumed_from", "seconds_per_step",
      "first_step_seconds", "curves"}``: the final state, the whole metrics log (resumed part
      included), the step the run resumed from (None: a fresh start), the mean wall time of the
      steps after the first of this process, the first's (compilation included), and whether
      the PNG was written.
    """
    out = pathlib.Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    manager = _manager(out, cfg.keep_checkpoints)
    try:
        return _run(cfg, out, manager, progress, on_step, log)
    finally:
        manager.close()


def _run(cfg, out, manager, progress, on_step, log) -> dict:
    """The body of :func:`run` with the checkpoint manager open."""
    import jax
    import jax.numpy as jnp
    from tqdm.auto import tqdm

    from xsv_jax.model import network

    steps_saved = sorted(manager.all_steps())
    if (out / CONFIG_FILE).exists():
        _check_same_config(out, cfg)
    elif steps_saved:
        raise TrainError(f"{out} holds checkpoints but no {CONFIG_FILE}: the run cannot be resumed")
    else:
        (out / CONFIG_FILE).write_text(json.dumps(cfg.to_dict(), indent=1) + "\n", encoding="utf-8")
    optimizer, train_step, _ = _programs_of(cfg)
    params = network.random_params(model_config(cfg), seed=cfg.seed)
    opt_state = optimizer.init(params)
    resumed_from, records = None, []
    if steps_saved:
        resumed_from = steps_saved[-1]
        params, opt_state = _restore(manager, resumed_from, params, opt_state, cfg)
        log(f"resumed from the checkpoint of step {resumed_from} in {out / CHECKPOINTS}")
        # the steps logged after that checkpoint (a killed run's) are done again
        records = [r for r in read_metrics(out / METRICS_FILE) if r.get("step", math.inf) <= resumed_from]
    start = resumed_from or 0
    (out / METRICS_FILE).write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    schedule_lr = _schedule(cfg)
    scenes = _Scenes(cfg)
    curves = None

    def write(record):
        records.append(record)
        with open(out / METRICS_FILE, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")

    def eval_now(step):
        nonlocal curves
        metrics = evaluate(cfg, params, scenes)
        write({"split": "eval", "step": step, **metrics})
        log(f"step {step}: eval " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()))
        curves = plot_curves(records, out / CURVES_FILE)

    if resumed_from is None:
        eval_now(0)
    times = []
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress, desc="xsv-train", dynamic_ncols=True)
    try:
        for step in range(start + 1, cfg.steps + 1):
            t0 = time.perf_counter()
            batch = make_batch(cfg, batch_seeds(cfg, step - 1), scenes)
            params, opt_state, metrics = train_step(params, opt_state, {k: jnp.asarray(v) for k, v in batch.items()})
            record = {"split": "train", "step": step, **{k: float(metrics[k]) for k in _TRAIN_KEYS}}
            record["lr"] = float(schedule_lr(step - 1))
            times.append(time.perf_counter() - t0)
            write(record)
            if not math.isfinite(record["loss"]):
                raise TrainError(
                    f"the loss is not finite at step {step} ({record['loss']}); the run stops (lower optim.lr or "
                    "lengthen optim.warmup_steps, in a new output_dir)"
                )
            bar.update(1)
            bar.set_postfix(loss=f"{record['loss']:.4g}")
            if on_step is not None:
                on_step(step, record)
            if step % cfg.eval_every == 0 or step == cfg.steps:
                eval_now(step)
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                _save(manager, step, params, opt_state, cfg)
                log(f"step {step}: checkpoint {out / CHECKPOINTS / str(step)}")
    finally:
        bar.close()
    if resumed_from == cfg.steps:
        curves = plot_curves(records, out / CURVES_FILE)
    jax.block_until_ready(params)
    per_step = float(np.mean(times[1:])) if len(times) > 1 else None
    return {
        "params": params,
        "opt_state": opt_state,
        "step": cfg.steps,
        "records": records,
        "resumed_from": resumed_from,
        "seconds_per_step": per_step,
        "first_step_seconds": times[0] if times else None,
        "curves": curves,
    }


def _schedule(cfg: TrainConfig):
    from xsv_jax.train import make_schedule

    return make_schedule(cfg.lr, cfg.warmup_steps, cfg.steps, cfg.min_lr)


# ------------------------------------------------------------------------------------- export
def export_model(run_dir, dest, *, step: Optional[int] = None) -> dict:
    """Writes checkpoint ``step`` (default: the newest) of the run in ``run_dir`` as a model
    directory that :func:`xsv_jax.load_pretrained` and ``xsv-stream --checkpoint`` read.

    ``dest`` gets ``config.json`` (the :class:`xsv_jax.ModelConfig`), ``params.safetensors``
    (the params only, float32) and ``training.json``: the run's config (without its
    ``output_dir``), the step, the number
    of parameters and the run's evaluation at that step (``None`` when it logged none). The
    files are written into a hidden sibling and moved into place, so a failure leaves no
    partial ``dest``. Raises :class:`TrainError` (one line) for a folder that is not a run, a
    step without a checkpoint, or a ``dest`` that exists and is not empty.

    Returns:
      the contents of ``training.json``.
    """
    import jax

    from xsv_jax.loading.converted import write_model_dir
    from xsv_jax.model import network

    run_dir, dest = pathlib.Path(run_dir), pathlib.Path(dest)
    if not (run_dir / CONFIG_FILE).is_file():
        raise TrainError(f"{run_dir} is not a training run (it has no {CONFIG_FILE})")
    try:
        saved = json.loads((run_dir / CONFIG_FILE).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise TrainError(f"{run_dir / CONFIG_FILE} cannot be read ({err})") from None
    cfg = parse_config(saved, output_dir=str(run_dir))
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise TrainError(f"{dest} exists and is not an empty folder")
    manager = _manager(run_dir, cfg.keep_checkpoints)
    try:
        steps = sorted(manager.all_steps())
        if not steps:
            raise TrainError(f"the run in {run_dir} has no checkpoint yet")
        if step is None:
            step = steps[-1]
        elif step not in steps:
            raise TrainError(f"the run in {run_dir} has no checkpoint of step {step}; it has {steps}")
        optimizer, _, _ = _programs_of(cfg)
        params = network.random_params(model_config(cfg), seed=cfg.seed)
        params, _ = _restore(manager, step, params, optimizer.init(params), cfg)
    finally:
        manager.close()
    evals = [r for r in read_metrics(run_dir / METRICS_FILE) if r.get("split") == "eval" and r.get("step") == step]
    run_config = {k: v for k, v in cfg.to_dict().items() if k != "output_dir"}  # a path of this machine
    info = {
        "run_config": run_config,
        "step": int(step),
        "num_params": int(sum(np.prod(x.shape) for x in jax.tree.leaves(params))),
        "eval": evals[-1] if evals else None,
    }
    params = jax.tree.map(np.asarray, params)
    write_model_dir(dest, params, model_config(cfg), {TRAINING_FILE: json.dumps(info, indent=1) + "\n"})
    return info
