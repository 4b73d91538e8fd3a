"""FLOP accounting: the per-frame table of the released model, and the stream's keys."""

import pytest

from xsv_jax import CacheConfig, ModelConfig
from xsv_jax.model.flops import dpt_head_flops, flops_per_frame, stream_keys

G, M = 1e9, 1e6
RELEASED = ModelConfig()

# (H, W) -> N, patch embed, linear, DINO + frame attention, global attention per key (M),
# depth head, point head, all in G unless noted (torch's FLOP counter on the reference).
TABLE = {
    (392, 518): (1041, 1.25, 1886.2, 213.1, 102.3, 225.7, 225.8),
    (518, 518): (1374, 1.65, 2489.6, 371.2, 135.1, 298.5, 298.6),
    (378, 518): (1004, 1.20, 1819.2, 198.2, 98.7, 217.9, 217.9),
}


@pytest.mark.parametrize("hw", list(TABLE))
def test_spec_table(hw):
    n, patch, linear, frame_att, per_key, depth, point = TABLE[hw]
    assert RELEASED.tokens_per_frame(hw) == n
    f = flops_per_frame(RELEASED, hw, keys_attended=n)
    assert f["patch_embed"] / G == pytest.approx(patch, abs=0.005)
    assert f["linear"] / G == pytest.approx(linear, abs=0.05)
    assert f["frame_attention"] / G == pytest.approx(frame_att, abs=0.05)
    f2 = flops_per_frame(RELEASED, hw, keys_attended=n + 1)
    assert (f2["global_attention"] - f["global_attention"]) / M == pytest.approx(per_key, abs=0.05)
    assert f["global_attention"] == pytest.approx(n * per_key * M, rel=1e-3)
    assert f["depth_head"] / G == pytest.approx(depth, abs=0.05)
    assert f["point_head"] / G == pytest.approx(point, abs=0.06)  # the table rounds 225.748 up
    assert f["camera_head"] / G == pytest.approx(1.73, abs=0.005)


def test_verified_exact_values():
    """The torch-FLOP-counter-verified figures at N = 1041."""
    f = flops_per_frame(RELEASED, (392, 518), keys_attended=1041)
    assert f["linear"] / G == pytest.approx(1886.23, abs=0.005)
    assert f["patch_embed"] / G == pytest.approx(1.2476, abs=5e-5)
    assert f["depth_head"] / G == pytest.approx(225.72, abs=0.005)
    h, w, h4, w4 = 28, 37, 14, 19
    assert dpt_head_flops(RELEASED.depth_head, (392, 518)) == 211_214_848 * h * w + 25_952_256 * h4 * w4


@pytest.mark.parametrize("keys, total", [(1041, 2207), (2082, 2314), (3123, 2420), (10 * 1041, 3166)])
def test_aggregator_totals(keys, total):
    f = flops_per_frame(RELEASED, (392, 518), keys_attended=keys)
    assert f["aggregator"] / G == pytest.approx(total, abs=0.6)
    assert f["total"] == pytest.approx(f["aggregator"] + f["camera_head"] + f["depth_head"] + f["point_head"])


def test_aggregator_total_frame_99():
    f = flops_per_frame(RELEASED, (392, 518), keys_attended=100 * 1041)
    assert f["aggregator"] / 1e12 == pytest.approx(12.75, abs=0.005)


def test_camera_keys_grow_attention_only():
    base = flops_per_frame(RELEASED, (392, 518), 1041)
    later = flops_per_frame(RELEASED, (392, 518), 1041, camera_keys=[41, 42, 43, 44])
    # 4 blocks x 4 * 2048 per key (32 768 per key), table: 1.728e9 + 32 768 * sum(L_j)
    assert later["camera_head"] - base["camera_head"] == pytest.approx(32_768 * (170 - 10))
    with pytest.raises(ValueError, match="4 entries"):
        flops_per_frame(RELEASED, (392, 518), 1041, camera_keys=[1, 2])


def test_stream_keys_follow_the_policy():
    hw = (56, 84)
    n = RELEASED.tokens_per_frame(hw)  # 29
    unbounded = CacheConfig(policy="unbounded")
    assert [stream_keys(RELEASED, unbounded, hw, t)[0] for t in range(4)] == [n, 2 * n, 3 * n, 4 * n]
    assert stream_keys(RELEASED, unbounded, hw, 2)[1] == [9, 10, 11, 12]
    window = CacheConfig(policy="sliding_window", max_tokens=40)
    assert [stream_keys(RELEASED, window, hw, t)[0] for t in range(4)] == [n, 2 * n, 40 + n, 40 + n]
    xs = CacheConfig(max_tokens=40)  # xstream keeps max(max_tokens, 2N) = 58
    assert [stream_keys(RELEASED, xs, hw, t)[0] for t in range(4)] == [n, 2 * n, 58 + n, 58 + n]


def test_small_model_scales_with_config():
    small = RELEASED.replace(track_head=None)
    f = flops_per_frame(small, (56, 84), 29)
    assert all(v > 0 for v in f.values())
    no_heads = small.replace(depth_head=None, point_head=None, camera_head=None)
    g = flops_per_frame(no_heads, (56, 84), 29)
    assert g["total"] == pytest.approx(g["aggregator"]) and g["depth_head"] == 0.0
