"""The head registry (``xsv_jax.model.heads.registry``) is the one list of heads: the config's sections,
the params tree, the loadable heads, the CLI's outputs, the FLOP totals and the float32 modules
are all read from it; the activation tables are what the heads apply and what validation accepts."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import convert.cli
import xsv_jax
from xsv_jax.cli import stream as cli
from xsv_jax.loading import converted
from xsv_jax.model import flops, precision
from xsv_jax.model.config import CameraHeadConfig, DPTHeadConfig, ModelConfig
from xsv_jax.model.heads import activations, camera, dpt, registry
from xsv_jax.model.network import DENSE_HEADS

#: the released model's heads (a new row, absent from the released model, leaves them as they are)
NAMES = ("camera_head", "depth_head", "point_head", "track_head")


def test_the_table_holds_the_released_heads():
    assert tuple(h.name for h in registry.HEADS if h.released is not None) == NAMES
    assert set(registry.names("dense")) >= {"depth_head", "point_head"}
    assert registry.by_name("point_head").outputs == ("world_points", "world_points_conf")
    with pytest.raises(KeyError, match="no head 'no_such_head'"):
        registry.by_name("no_such_head")


def test_config_sections_come_from_the_table():
    fields = [f.name for f in dataclasses.fields(ModelConfig)]
    assert fields == ["patch_embed", "aggregator", *registry.names()]
    released = ModelConfig()
    assert all((getattr(released, h.name) is None) == (h.released is None) for h in registry.HEADS)
    assert released.depth_head == DPTHeadConfig(output_dim=2, activation="exp")
    assert released.point_head == DPTHeadConfig(output_dim=4, activation="inv_log")
    assert released.camera_head == CameraHeadConfig()
    assert list(released.to_dict()) == fields
    assert ModelConfig.from_dict(released.to_dict()) == released
    tiny = ModelConfig.tiny()
    assert tiny.track_head is None and ModelConfig.tiny(track_head=True).track_head is not None
    assert tiny.depth_head.activation == "exp" and tiny.point_head.output_dim == 4


def test_every_consumer_reads_the_table():
    assert DENSE_HEADS == registry.dense_outputs()
    assert {
        "depth_head": ("depth", "depth_conf"),
        "point_head": ("world_points", "world_points_conf"),
    }.items() <= DENSE_HEADS.items()
    assert converted.HEADS == registry.skippable() == registry.names()
    assert cli.OUTPUT_KEYS == ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
    assert cli.STORE_KEYS[2:9] == (
        "pose_enc",
        "extrinsic",
        "intrinsic",
        "depth",
        "depth_conf",
        "world_points",
        "world_points_conf",
    )
    assert precision.FLOAT32_MODULES == ("camera_head",)
    counted = [k for k in flops.flops_per_frame(ModelConfig(), (392, 518), 1041) if k.endswith("_head")]
    assert counted == [h.name for h in registry.HEADS if h.flops and h.released is not None]
    assert {"camera_head", "depth_head", "point_head"} <= set(counted) and "track_head" not in counted
    help_text = " ".join(convert.cli.build_parser().format_help().split())
    assert f"leave out a head ({', '.join(registry.skippable())})" in help_text


def test_a_skipped_head_is_left_out_and_only_heads_can_be_skipped():
    config = converted._without(ModelConfig.tiny(), ("point_head",))
    assert config.point_head is None and config.depth_head is not None
    with pytest.raises(ValueError, match="only heads can be skipped"):
        converted._without(ModelConfig.tiny(), ("aggregator",))


def test_the_params_tree_has_one_subtree_per_configured_head():
    tree = xsv_jax.abstract_params(ModelConfig.tiny(track_head=True))
    assert sorted(tree) == sorted(("aggregator", *NAMES))
    assert sorted(xsv_jax.abstract_params(ModelConfig.tiny().replace(point_head=None))) == [
        "aggregator",
        "camera_head",
        "depth_head",
    ]


def test_abstract_params_is_traced_once_per_config_and_returns_new_containers(monkeypatch):
    """The loaders and ``random_params`` call it on every load: the second call of a config
    does not trace the model again, and what a caller does to the returned tree does not reach
    the next call."""
    import xsv_jax.model.network as model

    config = ModelConfig.tiny(width=64, depth=1, camera_heads=1)
    first = xsv_jax.abstract_params(config)
    traced = []
    monkeypatch.setattr(model, "_init_params", lambda *a: traced.append(a))
    first["aggregator"].clear()
    second = xsv_jax.abstract_params(config)
    assert not traced
    assert second["aggregator"] and jax.tree.structure(second) != jax.tree.structure(first)
    assert jax.tree.leaves(second) == jax.tree.leaves(xsv_jax.abstract_params(config))


def test_a_bad_row_is_refused():
    with pytest.raises(ValueError, match="unknown kind"):
        registry.Head("normal_head", "conv", ("normals", "normals_conf"))
    with pytest.raises(ValueError, match="two outputs"):
        registry.Head("normal_head", "dense", ("normals",))
    with pytest.raises(ValueError, match="ending in '_head'"):
        registry.Head("normals", "dense", ("normals", "normals_conf"))


X = jnp.asarray(np.linspace(-2.0, 2.0, 24, dtype=np.float32).reshape(2, 3, 4))


@pytest.mark.parametrize("name", sorted(activations.DENSE))
def test_dense_activations_are_the_table_and_validation_accepts_each(name):
    pred, conf = dpt.activate_head(X, name, "expp1")
    np.testing.assert_array_equal(pred, activations.DENSE[name](X[..., :-1]))
    np.testing.assert_array_equal(conf, 1 + jnp.exp(X[..., -1]))
    DPTHeadConfig(activation=name).validate(24)


@pytest.mark.parametrize("name", sorted(activations.POSE))
def test_pose_activations_are_the_table_and_validation_accepts_each(name):
    cfg = CameraHeadConfig(trans_act=name, quat_act=name, fl_act=name)
    cfg.validate()
    y = jnp.asarray(np.linspace(-1.0, 1.0, 18, dtype=np.float32).reshape(2, 9))
    np.testing.assert_array_equal(camera.activate_pose(y, cfg), activations.POSE[name](y))


def test_names_outside_the_tables_are_refused_by_validation_and_by_the_heads():
    with pytest.raises(ValueError, match="unknown activation 'tanh'"):
        ModelConfig.tiny().replace(depth_head=dataclasses.replace(ModelConfig.tiny().depth_head, activation="tanh"))
    with pytest.raises(ValueError, match="unknown conf_activation 'softplus'"):
        DPTHeadConfig(conf_activation="softplus").validate(24)
    DPTHeadConfig(activation="tanh", feature_only=True).validate(24)  # a feature head has no activation
    with pytest.raises(ValueError, match="unknown activation trans_act='tanh'"):
        CameraHeadConfig(trans_act="tanh").validate()
    with pytest.raises(ValueError, match="unknown pose activation 'tanh'"):
        camera.activate_pose(jnp.zeros((1, 9)), CameraHeadConfig(trans_act="tanh"))
    assert set(activations.CONFIDENCE) == {"expp1", "expp0", "sigmoid"}


def test_the_stream_state_column_says_which_heads_the_stream_state_carries():
    """Leaving a head out changes the stream state's structure exactly when its row says it
    carries stream state (the camera trunk's caches, the track queries)."""
    base = ModelConfig.tiny(width=64, depth=2, track_head=True)
    queries = np.zeros((1, 2), np.float32)

    def structure(config):
        q = queries if config.track_head is not None else None
        return jax.tree.structure(xsv_jax.init_state(config, image_hw=(28, 42), query_points=q))

    full = structure(base)
    checked = 0
    for head in registry.HEADS:
        if getattr(base, head.name) is not None:
            assert (structure(base.replace(**{head.name: None})) != full) == head.stream_state, head.name
            checked += 1
    assert checked >= 4
