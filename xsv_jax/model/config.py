"""Model configuration: frozen dataclasses, with the released architecture as the default.

``ModelConfig()`` is the released StreamVGGT (DINOv2 ViT-L/14 with registers, a 24-layer
alternating-attention aggregator, camera / depth / point / track heads, 1.26 B parameters).
``ModelConfig.from_reference(d)`` builds a config from the reference modules' constructor
arguments (the schema of the fixtures' ``config.json``), so a model of any depth, width,
head count, layer-index list or image size can be described.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Optional, Sequence

from xsv_jax.model.heads import activations
from xsv_jax.model.heads.registry import HEADS

__all__ = [
    "AggregatorConfig",
    "CameraHeadConfig",
    "DPTHeadConfig",
    "DinoConfig",
    "HEAD_CONFIGS",
    "ModelConfig",
    "TrackHeadConfig",
]


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


# Bounds on every integer field (by name): far beyond any released model, small enough that
# building the model abstractly stays quick. Fields not listed must lie in [0, 2**20].
_INT_RANGES = {
    "img_size": (1, 8192),
    "patch_size": (1, 256),
    "embed_dim": (1, 16384),
    "dim_in": (1, 32768),
    "depth": (1, 256),
    "trunk_depth": (1, 256),
    "num_heads": (1, 1024),
    "num_register_tokens": (0, 64),
    "num_iterations": (1, 64),
    "features": (1, 16384),
    "output_dim": (1, 64),
    "down_ratio": (1, 64),
    "iters": (1, 64),
    "stride": (1, 64),
    "corr_levels": (1, 32),
    "corr_radius": (1, 64),
    "hidden_size": (1, 16384),
    "num_virtual_tracks": (1, 65536),
    "max_scale": (1, 65536),
    "out_channels": (1, 16384),
    "intermediate_layer_idx": (0, 255),
}
_FLOAT_RANGES = {
    "mlp_ratio": (1e-3, 64.0),
    "ln_eps": (0.0, 1.0),
    "adaln_eps": (0.0, 1.0),
    "rope_freq": (1e-6, 1e12),
    "interpolate_offset": (-1.0, 1.0),
}
_MAX_CONFIG_BYTES = 1 << 20
# The reference constructors' arguments this model does not use, by section of the reference
# schema (the fixtures' config.json); any other key is refused, as in the project's schema.
_DPT_REFERENCE = (
    "conf_activation",
    "feature_only",
    "out_channels",
    "intermediate_layer_idx",
    "pos_embed",
    "down_ratio",
    "patch_size",
    "features",
    "dim_in",
    "output_dim",
    "activation",
)
_CAMERA_REFERENCE = ("fl_act", "init_values", "pose_encoding_type", "quat_act", "trans_act")
_TRACK_REFERENCE = ("corr_levels", "corr_radius", "predict_conf", "hidden_size", "iters")
_TRACKER_REFERENCE = (
    "cls",
    "stride",
    "corr_levels",
    "corr_radius",
    "latent_dim",
    "hidden_size",
    "use_spaceatt",
    "depth",
    "max_scale",
    "predict_conf",
    "updateformer",
)


def _head_reference_extra(name: str, kind: str) -> dict:
    """The reference sections of one head (see :mod:`xsv_jax.model.heads.registry`) and their unused keys."""
    if kind == "camera":
        return {name: _CAMERA_REFERENCE}
    if kind == "dense":
        return {name: _DPT_REFERENCE}
    return {
        f"{name}_feature_extractor": _DPT_REFERENCE,
        name: _TRACK_REFERENCE,
        f"{name}_tracker_effective": _TRACKER_REFERENCE,
    }


_REFERENCE_EXTRA = {
    "aggregator": (
        "aa_block_size",
        "aa_order",
        "patch_embed",
        "qk_norm",
        "init_values",
        "proj_bias",
        "ffn_bias",
        "qkv_bias",
    ),
    "patch_embed_dino": (
        "block_chunks",
        "drop_path_rate",
        "drop_path_uniform",
        "ffn_layer",
        "in_chans",
        "init_values",
        "qk_norm",
    ),
    **{k: v for h in HEADS for k, v in _head_reference_extra(h.name, h.kind).items()},
    "updateformer": (
        "space_depth",
        "time_depth",
        "input_dim",
        "hidden_size",
        "num_heads",
        "output_dim",
        "mlp_ratio",
        "add_space_attn",
        "num_virtual_tracks",
    ),
    "runtime": ("batch_size", "camera_num_iterations", "device", "dpt_frames_chunk_size", "dtype", "torch_threads"),
}


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_int(v: Any, name: str, where: str) -> None:
    lo, hi = _INT_RANGES.get(name, (0, 1 << 20))
    _check(_is_int(v) and lo <= v <= hi, f"{where}.{name} must be an integer in [{lo}, {hi}], got {_short(v)}")


def _short(v: Any) -> str:
    text = repr(v) if not _is_int(v) or v.bit_length() < 128 else f"an integer of {v.bit_length()} bits"
    return text if len(text) <= 60 else text[:57] + "..."


def _check_fields(cfg: Any, where: str) -> None:
    """Type and range of every field of the dataclass ``cfg`` (judged by its default's type)."""
    for f in dataclasses.fields(cfg):
        v, default, here = getattr(cfg, f.name), f.default, f"{where}.{f.name}"
        if dataclasses.is_dataclass(default):
            _check(type(v) is type(default), f"{here} must be a section, got {_short(v)}")
            _check_fields(v, here)
        elif isinstance(default, bool):
            _check(isinstance(v, bool), f"{here} must be true or false, got {_short(v)}")
        elif isinstance(default, int):
            _check_int(v, f.name, where)
        elif isinstance(default, float):
            lo, hi = _FLOAT_RANGES.get(f.name, (-1e12, 1e12))
            _check(
                (_is_int(v) or isinstance(v, float)) and lo <= v <= hi,
                f"{here} must be a number in [{lo:g}, {hi:g}], got {_short(v)}",
            )
        elif isinstance(default, str):
            _check(isinstance(v, str), f"{here} must be a string, got {_short(v)}")
        elif isinstance(default, tuple):
            _check(
                isinstance(v, tuple) and len(v) <= 16, f"{here} must be a list of at most 16 integers, got {_short(v)}"
            )
            for item in v:
                _check_int(item, f.name, where)


@dataclasses.dataclass(frozen=True)
class DinoConfig:
    """DINOv2-with-registers patch embed (``aggregator.patch_embed``)."""

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0
    ln_eps: float = 1e-6

    @property
    def grid_size(self) -> int:
        """Side of the stored square position table (37 for 518 / 14)."""
        return self.img_size // self.patch_size

    @property
    def mlp_hidden(self) -> int:
        return int(self.embed_dim * self.mlp_ratio)

    def validate(self) -> None:
        _check(
            self.embed_dim % self.num_heads == 0,
            f"patch_embed: embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}",
        )
        _check(
            self.interpolate_antialias and self.interpolate_offset == 0.0,
            "patch_embed: only the released position-table interpolation is supported "
            "(antialiased bicubic, size-based: interpolate_antialias=True, interpolate_offset=0)",
        )


@dataclasses.dataclass(frozen=True)
class AggregatorConfig:
    """The alternating frame/global attention trunk (``aggregator``)."""

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qkv_bias: bool = True
    proj_bias: bool = True
    ffn_bias: bool = True
    qk_norm: bool = True
    rope_freq: float = 100.0
    ln_eps: float = 1e-5

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def mlp_hidden(self) -> int:
        return int(self.embed_dim * self.mlp_ratio)

    @property
    def patch_start_idx(self) -> int:
        """Index of the first patch token: 1 camera token + the register tokens."""
        return 1 + self.num_register_tokens

    def validate(self) -> None:
        _check(
            self.embed_dim % self.num_heads == 0,
            f"aggregator: embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}",
        )
        _check(self.head_dim % 4 == 0, f"aggregator: head_dim {self.head_dim} must be divisible by 4 for 2D RoPE")
        _check(
            self.num_register_tokens == 4,
            "aggregator: XStreamVGGT's pruning hard-codes 5 special tokens, so num_register_tokens must be 4",
        )


@dataclasses.dataclass(frozen=True)
class CameraHeadConfig:
    """Iterative camera-pose head (``camera_head``)."""

    dim_in: int = 2048
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_iterations: int = 4
    trans_act: str = "linear"
    quat_act: str = "linear"
    fl_act: str = "relu"
    ln_eps: float = 1e-5
    adaln_eps: float = 1e-6

    @property
    def head_dim(self) -> int:
        return self.dim_in // self.num_heads

    @property
    def mlp_hidden(self) -> int:
        return int(self.dim_in * self.mlp_ratio)

    def validate(self) -> None:
        _check(
            self.dim_in % self.num_heads == 0,
            f"camera_head: dim_in {self.dim_in} is not divisible by num_heads {self.num_heads}",
        )
        for name in ("trans_act", "quat_act", "fl_act"):
            _check(
                getattr(self, name) in activations.POSE,
                f"camera_head: unknown activation {name}={getattr(self, name)!r}",
            )


@dataclasses.dataclass(frozen=True)
class DPTHeadConfig:
    """A DPT dense head (``depth_head``, ``point_head``, or the track head's feature extractor)."""

    dim_in: int = 2048
    patch_size: int = 14
    output_dim: int = 2
    activation: str = "exp"
    conf_activation: str = "expp1"
    features: int = 256
    out_channels: tuple[int, ...] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, ...] = (4, 11, 17, 23)
    pos_embed: bool = True
    feature_only: bool = False
    down_ratio: int = 1
    ln_eps: float = 1e-5

    def validate(self, depth: int) -> None:
        _check(
            len(self.out_channels) == 4 and len(self.intermediate_layer_idx) == 4,
            "DPT head: out_channels and intermediate_layer_idx must have 4 entries",
        )
        _check(
            all(0 <= i < depth for i in self.intermediate_layer_idx),
            f"DPT head: intermediate_layer_idx {self.intermediate_layer_idx} out of range for depth {depth}",
        )
        if self.pos_embed:
            _check(
                all(c % 4 == 0 for c in self.out_channels) and self.features % 8 == 0,
                "DPT head: the position embedding needs out_channels divisible by 4 and features by 8",
            )
        if not self.feature_only:
            _check(
                self.activation in activations.DENSE,
                f"DPT head: unknown activation {self.activation!r}, one of {sorted(activations.DENSE)}",
            )
            _check(
                self.conf_activation in activations.CONFIDENCE,
                f"DPT head: unknown conf_activation {self.conf_activation!r}, one of {sorted(activations.CONFIDENCE)}",
            )


@dataclasses.dataclass(frozen=True)
class TrackHeadConfig:
    """Point-tracking head (``track_head``): DPT feature extractor + iterative tracker."""

    dim_in: int = 2048
    patch_size: int = 14
    features: int = 128
    iters: int = 4
    predict_conf: bool = True
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384
    feature_extractor: DPTHeadConfig = DPTHeadConfig(
        features=128, output_dim=4, activation="inv_log", pos_embed=False, feature_only=True, down_ratio=2
    )
    depth: int = 6
    num_heads: int = 8
    mlp_ratio: float = 4.0
    num_virtual_tracks: int = 64
    max_scale: int = 518


def _tuple(x: Any) -> Any:
    return tuple(x) if isinstance(x, (list, tuple)) else x


def _reference_section(d: Any, section: str, cls: Any = None, optional: bool = True) -> Any:
    """Section ``section`` of a reference-schema dict ``d``: an object (or, when ``optional``,
    absent / null -> None) whose keys are ``cls``'s fields or the reference arguments this
    model ignores (:data:`_REFERENCE_EXTRA`); raises ValueError naming what is wrong."""
    value = d.get(section)
    if value is None and optional:
        return None
    _check(isinstance(value, dict), f"reference config section {section!r} must be an object, got {_short(value)}")
    known = set(_REFERENCE_EXTRA.get(section, ()))
    if cls is not None:
        known |= {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in value if k not in known)
    _check(
        not unknown, f"reference config section {section!r} has unknown keys {_short(unknown)}; known: {sorted(known)}"
    )
    return dict(value)


def _pick(cls, d: dict, section: str = "", strict: bool = False) -> Any:
    """Builds dataclass ``cls`` from the entries of ``d`` that name its fields.

    With ``strict`` any other key is an error (the project's own schema); the reference
    schema carries constructor arguments this model does not use, which are ignored.
    """
    _check(isinstance(d, dict), f"config section {section or cls.__name__!r} must be an object, got {_short(d)}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in d if k not in fields)
    _check(
        not (strict and unknown),
        f"config section {section!r} has unknown keys {_short(unknown)}; known: {sorted(fields)}",
    )
    return cls(**{k: _tuple(v) for k, v in d.items() if k in fields})


#: The config section class of each kind of head (:data:`xsv_jax.model.heads.registry.KINDS`).
HEAD_CONFIGS = {"camera": CameraHeadConfig, "dense": DPTHeadConfig, "track": TrackHeadConfig}


def _released(head) -> Any:
    return None if head.released is None else HEAD_CONFIGS[head.kind](**head.released)


# The sections of ModelConfig: the trunk's, then one optional section per head of the registry.
_Sections = dataclasses.make_dataclass(
    "_Sections",
    [
        ("patch_embed", DinoConfig, dataclasses.field(default=DinoConfig())),
        ("aggregator", AggregatorConfig, dataclasses.field(default=AggregatorConfig())),
    ]
    + [(h.name, Optional[HEAD_CONFIGS[h.kind]], dataclasses.field(default=_released(h))) for h in HEADS],
    frozen=True,
    namespace={"__module__": __name__},
)


def _validate_head(head, cfg: Any, agg: AggregatorConfig) -> None:
    """The checks of one head's section ``cfg`` against the aggregator, by the head's kind."""
    if head.kind == "track":
        return  # the track head's section has no checks beyond its fields'
    if head.kind == "camera":
        cfg.validate()
    else:
        cfg.validate(agg.depth)
    _check(
        cfg.dim_in == 2 * agg.embed_dim, f"{head.name}.dim_in {cfg.dim_in} must be 2*embed_dim = {2 * agg.embed_dim}"
    )


def _tiny_head(head, width: int, depth: int, layers: tuple, camera_heads: int) -> Any:
    """The small section of ``head`` in :meth:`ModelConfig.tiny`."""
    extra = dict(head.tiny or {})
    if head.kind == "camera":
        return CameraHeadConfig(
            dim_in=2 * width, trunk_depth=min(depth, 2), num_heads=camera_heads, mlp_ratio=1.0, **extra
        )
    if head.kind == "dense":
        return DPTHeadConfig(
            dim_in=2 * width, features=24, out_channels=(12, 24, 48, 48), intermediate_layer_idx=layers, **extra
        )
    return TrackHeadConfig(
        dim_in=2 * width,
        features=16,
        iters=2,
        corr_levels=2,
        corr_radius=1,
        hidden_size=32,
        depth=1,
        num_heads=2,
        num_virtual_tracks=4,
        feature_extractor=DPTHeadConfig(
            dim_in=2 * width,
            features=16,
            out_channels=(8, 16, 32, 32),
            intermediate_layer_idx=layers,
            output_dim=4,
            activation="inv_log",
            pos_embed=False,
            feature_only=True,
            down_ratio=2,
        ),
        **extra,
    )


def _reference_head(head, d: dict, camera_iterations: Any) -> Any:
    """The section of ``head`` from the reference schema ``d`` (None when absent), by its kind."""
    name = head.name
    if head.kind == "camera":
        if d.get(name) is None:
            return None
        cam_d = _reference_section(d, name, CameraHeadConfig)
        if cam_d.get("pose_encoding_type", "absT_quaR_FoV") != "absT_quaR_FoV":
            raise ValueError(f"{name}: unsupported pose_encoding_type {cam_d['pose_encoding_type']!r}")
        return dataclasses.replace(_pick(CameraHeadConfig, cam_d), num_iterations=camera_iterations)
    if head.kind == "dense":
        section = _reference_section(d, name, DPTHeadConfig)
        return _pick(DPTHeadConfig, section) if section is not None else None
    if d.get(name) is None:
        return None
    tr = _reference_section(d, name, TrackHeadConfig)
    fe = _reference_section(d, f"{name}_feature_extractor", DPTHeadConfig)
    if fe is None:
        fe = dict(
            dim_in=tr.get("dim_in", 2048),
            patch_size=tr.get("patch_size", 14),
            features=tr.get("features", 128),
            output_dim=4,
            activation="inv_log",
            pos_embed=False,
            feature_only=True,
            down_ratio=2,
        )
    eff = _reference_section(d, f"{name}_tracker_effective") or {}
    uf = _reference_section(eff, "updateformer") or {}
    return dataclasses.replace(
        _pick(TrackHeadConfig, tr),
        feature_extractor=_pick(DPTHeadConfig, fe),
        depth=eff.get("depth", 6),
        num_heads=uf.get("num_heads", 8),
        mlp_ratio=uf.get("mlp_ratio", 4.0),
        num_virtual_tracks=uf.get("num_virtual_tracks", 64),
        max_scale=eff.get("max_scale", 518),
    )


@dataclasses.dataclass(frozen=True)
class ModelConfig(_Sections):
    """The whole model. ``ModelConfig()`` is the released StreamVGGT architecture.

    Sections ``patch_embed`` (:class:`DinoConfig`), ``aggregator`` (:class:`AggregatorConfig`) and
    one optional section per head of :data:`xsv_jax.model.heads.registry.HEADS`: ``camera_head``
    (:class:`CameraHeadConfig`), ``depth_head`` and ``point_head`` (:class:`DPTHeadConfig`),
    ``track_head`` (:class:`TrackHeadConfig`); None leaves that head out.
    """

    def __post_init__(self):
        self.validate()

    @property
    def patch_size(self) -> int:
        return self.aggregator.patch_size

    def tokens_per_frame(self, image_hw: Sequence[int]) -> int:
        """N = 1 camera + registers + (H/14)(W/14) patch tokens."""
        h, w = image_hw
        p = self.patch_size
        return self.aggregator.patch_start_idx + (h // p) * (w // p)

    def validate(self) -> None:
        """Types, ranges and consistency of every section; raises ValueError."""
        sections = [("patch_embed", DinoConfig), ("aggregator", AggregatorConfig)]
        sections += [(h.name, HEAD_CONFIGS[h.kind]) for h in HEADS]
        for name, cls in sections:
            sub = getattr(self, name)
            if sub is None and name not in ("patch_embed", "aggregator"):
                continue
            _check(type(sub) is cls, f"config section {name!r} must be a {cls.__name__}")
            _check_fields(sub, name)
        for cfg, name in ((self.patch_embed, "patch_embed"), (self.aggregator, "aggregator")):
            _check(
                1 <= cfg.img_size // cfg.patch_size <= 1024,
                f"{name}: img_size / patch_size must be between 1 and 1024 patches",
            )
        self.patch_embed.validate()
        self.aggregator.validate()
        agg = self.aggregator
        _check(
            self.patch_embed.embed_dim == agg.embed_dim,
            f"patch_embed.embed_dim {self.patch_embed.embed_dim} != aggregator.embed_dim {agg.embed_dim}",
        )
        _check(self.patch_embed.patch_size == agg.patch_size, "patch_embed and aggregator patch sizes differ")
        for head in HEADS:
            cfg = getattr(self, head.name)
            if cfg is not None:
                _validate_head(head, cfg, agg)

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    @classmethod
    def tiny(
        cls, *, width: int = 128, depth: int = 4, camera_heads: int = 2, track_head: bool = False
    ) -> "ModelConfig":
        """A small random-weight architecture for tests, examples and the built-in demo.

        The default is the shape of the tiny reference fixture: a 2-block DINO and a 4-layer
        aggregator at width 128 (2 heads of 64, so the global caches quantize as in the released
        model), a 2-block camera trunk (2 heads of 128), small DPT heads; ~3 M parameters.

        Args:
          width: aggregator width (heads of 64 channels).
          depth: aggregator layers (DINO and camera trunk: ``min(depth, 2)`` blocks).
          camera_heads: camera trunk heads over ``2 * width`` channels (``2 * width // 64`` gives
            a trunk whose caches quantize too).
          track_head: add a small track head.
        """
        heads = max(width // 64, 1)
        layers = tuple(min(i, depth - 1) for i in (0, 1, 2, 3))
        sections = {
            h.name: _tiny_head(h, width, depth, layers, camera_heads)
            if h.tiny is not None or (track_head and h.kind == "track")
            else None
            for h in HEADS
        }
        return cls(
            patch_embed=DinoConfig(embed_dim=width, depth=min(depth, 2), num_heads=heads, mlp_ratio=2.0),
            aggregator=AggregatorConfig(embed_dim=width, depth=depth, num_heads=heads, mlp_ratio=2.0),
            **sections,
        )

    # ------------------------------------------------------------------ serialisation
    @classmethod
    def from_reference(cls, d: dict) -> "ModelConfig":
        """Builds a config from the reference constructor arguments.

        ``d`` has the schema of the fixtures' ``config.json``: sections ``aggregator``,
        ``patch_embed_dino`` (optional: defaults to DINOv2 ViT-L/14-reg at the aggregator's
        width), and one per head (``camera_head``, ``depth_head``, ``point_head``, ``track_head``,
        the last with ``track_head_feature_extractor`` and ``track_head_tracker_effective``). A
        missing head section disables that head; the ``runtime`` section may set
        ``camera_num_iterations``.
        """
        if not isinstance(d, dict) or "aggregator" not in d:
            raise ValueError("reference config must be a dict with at least an 'aggregator' section")
        agg_d = _reference_section(d, "aggregator", AggregatorConfig, optional=False)
        rope = agg_d.get("rope_freq")
        if rope is not None and (not isinstance(rope, (int, float)) or isinstance(rope, bool) or rope <= 0):
            raise ValueError(
                f"aggregator.rope_freq must be a positive number (RoPE is part of the released "
                f"model), got {_short(rope)}"
            )
        aggregator = _pick(AggregatorConfig, agg_d)
        if "patch_embed_dino" in d:
            dino = _pick(DinoConfig, _reference_section(d, "patch_embed_dino", DinoConfig, optional=False))
        else:
            base = {1024: (24, 16), 768: (12, 12), 384: (12, 6), 1536: (40, 24)}
            depth, heads = base.get(aggregator.embed_dim, (24, 16))
            dino = DinoConfig(
                img_size=aggregator.img_size,
                patch_size=aggregator.patch_size,
                embed_dim=aggregator.embed_dim,
                depth=depth,
                num_heads=heads,
            )
        iters = (_reference_section(d, "runtime") or {}).get("camera_num_iterations", 4)
        sections = {h.name: _reference_head(h, d, iters) for h in HEADS}
        return cls(patch_embed=dino, aggregator=aggregator, **sections)

    def to_dict(self) -> dict:
        """A JSON-able dict (the project's own schema); inverse of :meth:`from_dict`."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """Inverse of :meth:`to_dict`. Also accepts the reference schema (see :meth:`from_reference`).

        Every key, type and range is checked (unknown keys of the project's schema are
        errors) before anything is built; raises ValueError naming the offending entry.
        """
        _check(isinstance(d, dict), f"a model config must be an object, got {_short(d)}")
        agg = d.get("aggregator")
        if "patch_embed_dino" in d or (isinstance(agg, dict) and "patch_embed" in agg):
            return cls.from_reference(d)
        sections = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in d if k not in sections)
        _check(not unknown, f"model config has unknown sections {_short(unknown)}; known: {sorted(sections)}")

        def build(sub_cls, value, section):
            if value is None:
                return None
            _check(
                isinstance(value, dict), f"config section {section!r} must be an object or null, got {_short(value)}"
            )
            value = dict(value)
            for f in dataclasses.fields(sub_cls):  # a nested section (the track head's feature extractor)
                if dataclasses.is_dataclass(f.default) and isinstance(value.get(f.name), dict):
                    value[f.name] = build(type(f.default), value[f.name], f"{section}.{f.name}")
            return _pick(sub_cls, value, section, strict=True)

        return cls(
            patch_embed=build(DinoConfig, d.get("patch_embed", {}), "patch_embed"),
            aggregator=build(AggregatorConfig, d.get("aggregator", {}), "aggregator"),
            **{h.name: build(HEAD_CONFIGS[h.kind], d.get(h.name), h.name) for h in HEADS},
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_json_file(cls, path) -> "ModelConfig":
        """Reads a config file in the project's schema or the reference schema (validated)."""
        import pathlib

        p = pathlib.Path(path)
        if not p.exists():
            raise FileNotFoundError(f"config file {path} does not exist")
        try:
            _check(p.is_file(), f"config file {path} is not a regular file")
            _check(
                p.stat().st_size <= _MAX_CONFIG_BYTES, f"config file {path} is larger than {_MAX_CONFIG_BYTES} bytes"
            )
            d = json.loads(p.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"config file {path} does not exist") from None
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise ValueError(f"config file {path} is not valid JSON: {e}") from None
        return cls.from_dict(d)
