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


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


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
        _check(self.embed_dim % self.num_heads == 0,
               f"patch_embed: embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        _check(self.interpolate_antialias and self.interpolate_offset == 0.0,
               "patch_embed: only the released position-table interpolation is supported "
               "(antialiased bicubic, size-based: interpolate_antialias=True, interpolate_offset=0)")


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
        _check(self.embed_dim % self.num_heads == 0,
               f"aggregator: embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        _check(self.head_dim % 4 == 0,
               f"aggregator: head_dim {self.head_dim} must be divisible by 4 for 2D RoPE")
        _check(self.num_register_tokens == 4,
               "aggregator: XStreamVGGT's pruning hard-codes 5 special tokens, so num_register_tokens must be 4")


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
        _check(self.dim_in % self.num_heads == 0,
               f"camera_head: dim_in {self.dim_in} is not divisible by num_heads {self.num_heads}")
        for name in ("trans_act", "quat_act", "fl_act"):
            _check(getattr(self, name) in ("linear", "inv_log", "exp", "relu"),
                   f"camera_head: unknown activation {name}={getattr(self, name)!r}")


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
        _check(len(self.out_channels) == 4 and len(self.intermediate_layer_idx) == 4,
               "DPT head: out_channels and intermediate_layer_idx must have 4 entries")
        _check(all(0 <= i < depth for i in self.intermediate_layer_idx),
               f"DPT head: intermediate_layer_idx {self.intermediate_layer_idx} out of range for depth {depth}")
        if self.pos_embed:
            _check(all(c % 4 == 0 for c in self.out_channels) and self.features % 8 == 0,
                   "DPT head: the position embedding needs out_channels divisible by 4 and features by 8")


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
        features=128, output_dim=4, activation="inv_log", pos_embed=False, feature_only=True, down_ratio=2)
    depth: int = 6
    num_heads: int = 8
    mlp_ratio: float = 4.0
    num_virtual_tracks: int = 64
    max_scale: int = 518


def _tuple(x: Any) -> Any:
    return tuple(x) if isinstance(x, (list, tuple)) else x


def _pick(cls, d: dict, **renames) -> Any:
    """Builds dataclass ``cls`` from the entries of ``d`` that name its fields."""
    fields = {f.name for f in dataclasses.fields(cls)}
    kw = {}
    for key, value in d.items():
        key = renames.get(key, key)
        if key in fields:
            kw[key] = _tuple(value)
    return cls(**kw)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The whole model. ``ModelConfig()`` is the released StreamVGGT architecture."""

    patch_embed: DinoConfig = DinoConfig()
    aggregator: AggregatorConfig = AggregatorConfig()
    camera_head: Optional[CameraHeadConfig] = CameraHeadConfig()
    depth_head: Optional[DPTHeadConfig] = DPTHeadConfig(output_dim=2, activation="exp")
    point_head: Optional[DPTHeadConfig] = DPTHeadConfig(output_dim=4, activation="inv_log")
    track_head: Optional[TrackHeadConfig] = TrackHeadConfig()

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
        self.patch_embed.validate()
        self.aggregator.validate()
        agg = self.aggregator
        _check(self.patch_embed.embed_dim == agg.embed_dim,
               f"patch_embed.embed_dim {self.patch_embed.embed_dim} != aggregator.embed_dim {agg.embed_dim}")
        _check(self.patch_embed.patch_size == agg.patch_size, "patch_embed and aggregator patch sizes differ")
        if self.camera_head is not None:
            self.camera_head.validate()
            _check(self.camera_head.dim_in == 2 * agg.embed_dim,
                   f"camera_head.dim_in {self.camera_head.dim_in} must be 2*embed_dim = {2 * agg.embed_dim}")
        for name in ("depth_head", "point_head"):
            head = getattr(self, name)
            if head is not None:
                head.validate(agg.depth)
                _check(head.dim_in == 2 * agg.embed_dim,
                       f"{name}.dim_in {head.dim_in} must be 2*embed_dim = {2 * agg.embed_dim}")

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    @classmethod
    def tiny(cls, *, width: int = 128, depth: int = 4, camera_heads: int = 2,
             track_head: bool = False) -> "ModelConfig":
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
        dpt = dict(dim_in=2 * width, features=24, out_channels=(12, 24, 48, 48), intermediate_layer_idx=layers)
        track = None
        if track_head:
            track = TrackHeadConfig(
                dim_in=2 * width, features=16, iters=2, corr_levels=2, corr_radius=1, hidden_size=32,
                depth=1, num_heads=2, num_virtual_tracks=4,
                feature_extractor=DPTHeadConfig(dim_in=2 * width, features=16, out_channels=(8, 16, 32, 32),
                                                intermediate_layer_idx=layers, output_dim=4,
                                                activation="inv_log", pos_embed=False, feature_only=True,
                                                down_ratio=2))
        return cls(
            patch_embed=DinoConfig(embed_dim=width, depth=min(depth, 2), num_heads=heads, mlp_ratio=2.0),
            aggregator=AggregatorConfig(embed_dim=width, depth=depth, num_heads=heads, mlp_ratio=2.0),
            camera_head=CameraHeadConfig(dim_in=2 * width, trunk_depth=min(depth, 2), num_heads=camera_heads,
                                         mlp_ratio=1.0, trans_act="linear", quat_act="linear", fl_act="relu"),
            depth_head=DPTHeadConfig(output_dim=2, activation="exp", **dpt),
            point_head=DPTHeadConfig(output_dim=4, activation="inv_log", **dpt),
            track_head=track)

    # ------------------------------------------------------------------ serialisation
    @classmethod
    def from_reference(cls, d: dict) -> "ModelConfig":
        """Builds a config from the reference constructor arguments.

        ``d`` has the schema of the fixtures' ``config.json``: sections ``aggregator``,
        ``patch_embed_dino`` (optional: defaults to DINOv2 ViT-L/14-reg at the aggregator's
        width), ``camera_head``, ``depth_head``, ``point_head``, ``track_head`` (and
        ``track_head_feature_extractor``, ``track_head_tracker_effective``). A missing head
        section disables that head; the ``runtime`` section may set
        ``camera_num_iterations``.
        """
        if not isinstance(d, dict) or "aggregator" not in d:
            raise ValueError("reference config must be a dict with at least an 'aggregator' section")
        agg_d = dict(d["aggregator"])
        if "rope_freq" in agg_d and agg_d["rope_freq"] is not None and agg_d["rope_freq"] <= 0:
            raise ValueError("aggregator.rope_freq must be positive (RoPE is part of the released model)")
        aggregator = _pick(AggregatorConfig, agg_d)
        if "patch_embed_dino" in d:
            dino = _pick(DinoConfig, d["patch_embed_dino"])
        else:
            base = {1024: (24, 16), 768: (12, 12), 384: (12, 6), 1536: (40, 24)}
            depth, heads = base.get(aggregator.embed_dim, (24, 16))
            dino = DinoConfig(img_size=aggregator.img_size, patch_size=aggregator.patch_size,
                              embed_dim=aggregator.embed_dim, depth=depth, num_heads=heads)
        iters = d.get("runtime", {}).get("camera_num_iterations", 4)
        camera = None
        if d.get("camera_head") is not None:
            cam_d = dict(d["camera_head"])
            if cam_d.get("pose_encoding_type", "absT_quaR_FoV") != "absT_quaR_FoV":
                raise ValueError(f"camera_head: unsupported pose_encoding_type {cam_d['pose_encoding_type']!r}")
            camera = dataclasses.replace(_pick(CameraHeadConfig, cam_d), num_iterations=iters)
        depth_head = _pick(DPTHeadConfig, d["depth_head"]) if d.get("depth_head") is not None else None
        point_head = _pick(DPTHeadConfig, d["point_head"]) if d.get("point_head") is not None else None
        track = None
        if d.get("track_head") is not None:
            tr = dict(d["track_head"])
            fe = d.get("track_head_feature_extractor")
            if fe is None:
                fe = dict(dim_in=tr.get("dim_in", 2048), patch_size=tr.get("patch_size", 14),
                          features=tr.get("features", 128), output_dim=4, activation="inv_log",
                          pos_embed=False, feature_only=True, down_ratio=2)
            eff = d.get("track_head_tracker_effective", {})
            uf = eff.get("updateformer", {})
            track = dataclasses.replace(
                _pick(TrackHeadConfig, tr),
                feature_extractor=_pick(DPTHeadConfig, fe),
                depth=eff.get("depth", 6),
                num_heads=uf.get("num_heads", 8),
                mlp_ratio=uf.get("mlp_ratio", 4.0),
                num_virtual_tracks=uf.get("num_virtual_tracks", 64),
                max_scale=eff.get("max_scale", 518),
            )
        return cls(patch_embed=dino, aggregator=aggregator, camera_head=camera,
                   depth_head=depth_head, point_head=point_head, track_head=track)

    def to_dict(self) -> dict:
        """A JSON-able dict (the project's own schema); inverse of :meth:`from_dict`."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """Inverse of :meth:`to_dict`. Also accepts the reference schema (see :meth:`from_reference`)."""
        if "patch_embed_dino" in d or ("aggregator" in d and "patch_embed" in d.get("aggregator", {})):
            return cls.from_reference(d)

        def build(sub_cls, value):
            if value is None:
                return None
            value = dict(value)
            if sub_cls is TrackHeadConfig and isinstance(value.get("feature_extractor"), dict):
                value["feature_extractor"] = build(DPTHeadConfig, value["feature_extractor"])
            return _pick(sub_cls, value)

        return cls(
            patch_embed=build(DinoConfig, d.get("patch_embed", {})),
            aggregator=build(AggregatorConfig, d.get("aggregator", {})),
            camera_head=build(CameraHeadConfig, d.get("camera_head")),
            depth_head=build(DPTHeadConfig, d.get("depth_head")),
            point_head=build(DPTHeadConfig, d.get("point_head")),
            track_head=build(TrackHeadConfig, d.get("track_head")),
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_json_file(cls, path) -> "ModelConfig":
        """Reads a config file in the project's schema or the reference schema."""
        import pathlib

        try:
            d = json.loads(pathlib.Path(path).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"config file {path} does not exist") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"config file {path} is not valid JSON: {e}") from None
        return cls.from_dict(d)
