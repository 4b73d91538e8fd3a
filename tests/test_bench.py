"""xsv-bench smoke test: the JSON schema and the table (no timing assertions)."""

import json

import pytest

from xsv_jax import ModelConfig
from xsv_jax.cli import bench
from xsv_jax.model.flops import flops_per_frame

ROW_KEYS = {
    "frame",
    "latency_ms",
    "cache_len",
    "keys_attended",
    "cache_bytes",
    "cache_bytes_allocated",
    "flops",
    "flops_per_s",
}


def test_small_run_writes_the_schema(tmp_path, capsys):
    path = tmp_path / "out" / "bench.json"
    policies = ["unbounded", "xstream_int4"]  # the notebook runs all four
    argv = ["--small", "--frames", "3", "--policies", *policies, "--json", str(path), "--no-progress"]
    assert bench.main(argv) == 0
    printed = capsys.readouterr().out
    assert "GFLOP/s" in printed and "unbounded" in printed
    res = json.loads(path.read_text())
    assert res["schema"] == bench.SCHEMA and res["frames"] == 3 and res["report_frames"] == [1, 2, 3]
    assert {"platform", "cpu_count", "jax", "device"} <= set(res["machine"])
    config, hw = ModelConfig.tiny(), (56, 84)
    n = config.tokens_per_frame(hw)
    assert res["model"]["image_hw"] == list(hw) and res["model"]["tokens_per_frame"] == n
    assert res["max_tokens"] == 2 * n
    assert list(res["policies"]) == policies
    for name, pol in res["policies"].items():
        assert {"cache", "first_call_s", "compile_s", "mean_latency_ms", "mean_flops_per_s", "rows"} <= set(pol)
        rows = pol["rows"]
        assert [r["frame"] for r in rows] == [1, 2, 3]
        for r in rows:
            assert set(r) == ROW_KEYS
            assert r["latency_ms"] >= 0 and r["flops"] > 0 and r["cache_bytes"] > 0
            assert r["flops"] == pytest.approx(
                flops_per_frame(config, hw, r["keys_attended"])["total"], rel=1e-3
            )  # camera keys: tiny
            assert r["cache_bytes"] <= r["cache_bytes_allocated"]
        assert [r["keys_attended"] for r in rows][:2] == [n, 2 * n]
    unb, xs = res["policies"]["unbounded"]["rows"], res["policies"]["xstream_int4"]["rows"]
    assert [r["cache_len"] for r in unb] == [n, 2 * n, 3 * n]
    assert [r["cache_len"] for r in xs] == [n, 2 * n, 2 * n]  # bounded at max(max_tokens, 2N)
    assert res["policies"]["xstream_int4"]["cache"]["quant"] == "KCVT"
    assert xs[-1]["cache_bytes"] < unb[-1]["cache_bytes"]


def test_helpers():
    assert bench.report_frames(1) == [1]
    assert bench.report_frames(10) == [1, 2, 4, 8, 10]
    assert bench.report_frames(8) == [1, 2, 4, 8]
    assert bench.policy_cache("xstream_prune", 100).quant is None
    assert bench.policy_cache("xstream_int4", 100).quant == "KCVT"
    assert bench.policy_cache("sliding_window", 100).policy == "sliding_window"
    with pytest.raises(ValueError, match="unknown benchmark policy"):
        bench.policy_cache("lru", 100)


def test_bad_arguments(capsys):
    assert bench.main(["--small", "--size", "50", "50", "--json", "unused.json"]) == 2
    assert "multiples of 14" in capsys.readouterr().err
    assert bench.main(["--policies", "nope"]) == 2
