"""End-to-end parity of the compressed caches with XStreamVGGT on the tiny model.

Unquantized runs (prune, sliding window) are the same computation as the reference: every
output <= 1e-5 relative and the kept token identities identical at every frame and layer.
Quantized runs are chaotic (the fixture's sensitivity probe: a 1e-7 weight perturbation
moves them ~1e-2 / ~2e-4); they are held to 10x that probe, and the step-level arithmetic is
checked bit-exactly in test_quant.py.
"""

import jax
import numpy as np
import pytest

import xsv_jax
from conftest import load_json, load_npz, rel_err

OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def _cache_for(run: str, cfg_json: dict, frames: int, tokens: int) -> xsv_jax.CacheConfig:
    env = cfg_json["runs"][run]["env"]
    policy = {"XStreamVGGT": "xstream", "SlidingWindow": "sliding_window"}[env["KV_PRUNE_MODE"]]
    max_tokens = int(env["KV_CACHE_SIZE"])
    # a budget the stream never reaches prunes nothing; any such budget gives the same result
    max_tokens = min(max_tokens, frames * tokens + tokens)
    quant = env.get("KV_QUANT_MODE") or None
    return xsv_jax.CacheConfig(
        policy=policy, max_tokens=max_tokens, pool_size=int(env["KV_POOL_SIZE"]), quant=quant, record_ids=True
    )


def _run(run: str, images) -> tuple[dict, xsv_jax.CacheConfig]:
    """The reference outputs of fixture run ``run`` and the cache that reproduces it."""
    cfg_json = load_json("config.json")
    return load_npz(f"{run}.npz"), _cache_for(run, cfg_json, len(images), cfg_json["tokens_per_frame"])


def _stream_by_steps(tiny_model, cache):
    config, params, images, _ = tiny_model
    state = xsv_jax.init_state(config, cache, image_hw=images.shape[1:3])
    outs, ids, cam_ids = [], [], []
    for frame in images:
        state, out = xsv_jax.stream_step(params, state, frame, config=config, cache=cache)
        outs.append(jax.tree.map(np.asarray, out))
        n = int(state.global_kv[0].length)
        ids.append(np.stack([np.asarray(layer.ids)[0, :n] for layer in state.global_kv]))
        m = int(state.camera_kv[0].length)
        cam_ids.append(np.stack([np.asarray(layer.ids)[0, :m] for layer in state.camera_kv]))
    stacked = {k: np.stack([o[k][0] if o[k].ndim else o[k] for o in outs]) for k in outs[0]}
    return stacked, ids, cam_ids


def _unpad(row):
    return row[row >= 0]


def _runs(quantized: bool) -> list[str]:
    """The fixture's XStreamVGGT runs (read from config.json, so other fixture sets work too)."""
    try:
        runs = load_json("config.json")["runs"]
    except BaseException:  # fixtures absent: the test itself skips with the reason
        return ["xstream_prune", "xstream_window"] if not quantized else ["xstream_quant_KCVT"]
    return sorted(r for r, spec in runs.items() if bool(spec["env"].get("KV_QUANT_MODE")) == quantized)


@pytest.mark.parametrize("run", _runs(quantized=False))
def test_unquantized_compression_matches_reference(tiny_model, run):
    config, _, images, _ = tiny_model
    ref, cache = _run(run, images)
    ours, ids, cam_ids = _stream_by_steps(tiny_model, cache)
    for name in OUTPUTS:
        assert rel_err(ours[name], ref[name]) <= 1e-5, name
    np.testing.assert_array_equal(ours["cache_len"], ref["cache_len_global"][:, 0])
    for s in range(len(images)):
        for layer in range(config.aggregator.depth):
            np.testing.assert_array_equal(
                ids[s][layer], _unpad(ref["kept_ids_global"][s, layer]), err_msg=f"frame {s} layer {layer}"
            )
        for layer in range(config.camera_head.trunk_depth):
            np.testing.assert_array_equal(cam_ids[s][layer], _unpad(ref["kept_ids_camera"][s, layer]))
    assert (ref["cache_len_global"] == ref["cache_len_global"][:, :1]).all()  # one length for all layers


@pytest.mark.parametrize("run", _runs(quantized=False))
def test_unquantized_compression_tracks_match_reference(tiny_model, run):
    """The track head through a pruned / windowed stream: the same computation as the reference."""
    config, params, images, queries = tiny_model
    ref, cache = _run(run, images)
    out = xsv_jax.stream_scan(params, images, config=config, cache=cache, query_points=queries)
    for ours, name in (("track", "track"), ("vis", "track_vis"), ("track_conf", "track_conf")):
        assert rel_err(out[ours], ref[name]) <= 1e-5, name


@pytest.fixture(scope="module")
def quantized_streams(tiny_model):
    """``get(run)``: our stream_scan of fixture run ``run`` over all the frames, computed once
    (the probe test and the before-pruning test read the same run)."""
    config, params, images, _ = tiny_model
    done = {}

    def get(run):
        if run not in done:
            ref, cache = _run(run, images)
            done[run] = ref, xsv_jax.stream_scan(params, images, config=config, cache=cache)
        return done[run]

    return get


@pytest.mark.parametrize("run", _runs(quantized=True))
def test_quantized_stream_within_10x_of_sensitivity_probe(quantized_streams, run):
    probe = load_json("summary.json")["sensitivity_weights_x(1+1e-7*N(0,1))"][run]
    ref, ours = quantized_streams(run)
    errors = {name: rel_err(ours[name], ref[name]) for name in OUTPUTS}
    for name, err in errors.items():
        assert err <= 10 * probe[name], (name, err, probe[name])
    # before the first quantized token reaches attention (frame 0) the runs agree exactly-ish
    assert rel_err(ours["depth"][0], ref["depth"][0]) <= 1e-5
    np.testing.assert_array_equal(ours["cache_len"], ref["cache_len_global"][:, 0])


@pytest.mark.parametrize("run", _runs(quantized=True))
def test_quantized_stream_before_pruning_within_10x_of_quant_only_probe(tiny_model, quantized_streams, run):
    """Until pruning first acts, a prune+quant run is the quant-only computation, whose probe
    (~1e-4) is far below quantization's own effect (~1e-2): a run that skipped quantizing fails."""
    cfg_json = load_json("config.json")
    mode = cfg_json["runs"][run]["env"]["KV_QUANT_MODE"]
    probe = load_json("summary.json")["sensitivity_weights_x(1+1e-7*N(0,1))"][f"xstream_quant_only_{mode}"]
    images = tiny_model[2]
    n = cfg_json["tokens_per_frame"]
    _, cache = _run(run, images)
    ref, ours = quantized_streams(run)
    store = cache.capacity(n).store
    # frame s attends over (s + 1) n tokens; nothing was pruned while s n <= store
    frames = [s for s in range(len(images)) if (s + 1) * n <= store]
    assert len(frames) >= 2, "the fixture prunes too early to test quantization alone"
    # (the whole stream's first frames: a stream is causal, later frames do not change them)
    for name in OUTPUTS:
        err = rel_err(np.asarray(ours[name])[frames], ref[name][frames])
        assert err <= 10 * probe[name], (name, err, probe[name])


def test_quantized_cache_is_packed(tiny_model):
    config, params, images, _ = tiny_model
    cache = xsv_jax.CacheConfig(max_tokens=100, pool_size=16)  # xstream + KCVT INT4
    # the state's layout after two frames, traced (jax.eval_shape) without compiling a program
    _, state = jax.eval_shape(
        lambda p, v: xsv_jax.stream_scan(p, v, config=config, cache=cache, return_state=True), params, images[:2]
    )
    k, v = state.global_kv[0].k, state.global_kv[0].v
    assert k.codes.dtype == np.uint8 and v.codes.dtype == np.uint8
    assert k.codes.shape[-1] == config.aggregator.head_dim // 2  # two 4-bit codes a byte
    assert type(k).__name__ == "PerChannelQuant" and type(v).__name__ == "PerTokenQuant"
    # the camera trunk (head_dim 128) is never quantized, as in the reference
    assert state.camera_kv[0].k.dtype == np.float32


@pytest.mark.parametrize("run", _runs(quantized=True))
def test_quantized_stream_keeps_the_reference_ids_until_outputs_diverge(tiny_model, run):
    """The quantized run's kept ids against the reference's, at every layer of every frame up to
    and including the first frame that prunes (so the selection on the *stored codes*, what the
    reference ranks, is compared, not only the growth), and after it up to the first frame whose
    next outputs the quantizer's chaos (see the module docstring) has moved beyond 1e-5.

    How soon the chaos shows depends on the CPU's floating-point kernels: with AVX-512 the
    outputs agree to 1e-5 past the first pruned frame; without it the first pruned frame's own
    outputs already differ by ~5e-4 (the re-quantized cache's codes), while its kept ids, decided
    by score gaps far wider than that, still agree."""
    config, _, images, _ = tiny_model
    ref, cache = _run(run, images)
    ours, ids, _ = _stream_by_steps(tiny_model, cache)
    n = load_json("config.json")["tokens_per_frame"]
    store = cache.capacity(n).store
    first_prune = next((s for s in range(len(images)) if (s + 1) * n > store), None)
    if first_prune is None:  # a budget never reached: every frame keeps every token
        for s in range(len(images)):
            np.testing.assert_array_equal(ids[s][0], _unpad(ref["kept_ids_global"][s, 0]))
        return
    agree = [
        max(rel_err(ours[name][s + 1], ref[name][s + 1]) for name in OUTPUTS) <= 1e-5 for s in range(len(images) - 1)
    ]
    checked = max(agree.index(False) if False in agree else len(agree), first_prune + 1)
    for s in range(checked):
        for layer in range(config.aggregator.depth):
            np.testing.assert_array_equal(
                ids[s][layer], _unpad(ref["kept_ids_global"][s, layer]), err_msg=f"frame {s} layer {layer}"
            )
