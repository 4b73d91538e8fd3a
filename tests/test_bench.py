"""xsv-bench smoke test: the JSON schema and the table (no timing assertions)."""

import json
import pathlib

import hypothesis
import hypothesis.strategies as st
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
    """Three runs: ``unbounded`` alone, then ``--resume`` with ``xstream_int4`` added, which keeps
    the first run's ``unbounded`` as it was (its timings bit for bit) and runs only the other,
    then ``--resume`` with ``xstream_prune`` alone, which keeps both; the result's schema, rows
    and summary."""
    path = tmp_path / "out" / "bench.json"
    policies = ["unbounded", "xstream_int4"]  # the notebook runs all four
    argv = ["--small", "--frames", "3", "--json", str(path), "--no-progress"]
    assert bench.main([*argv, "--policies", "unbounded"]) == 0
    first = json.loads(path.read_text())
    assert list(first["policies"]) == ["unbounded"]
    capsys.readouterr()
    assert bench.main([*argv, "--policies", *policies, "--resume"]) == 0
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
    assert res["policies"]["unbounded"] == first["policies"]["unbounded"]  # kept, not run again
    summary = res["summary"]
    for name, per in summary.items():
        rows = res["policies"][name]["rows"]
        assert list(per) == ["1", "2", "3"]
        for f, row in per.items():
            window = sorted(r["latency_ms"] for r in rows)  # 3 frames: every report frame's window is all
            assert row["latency_ms"] == window[1] and row["cache_bytes"] == rows[int(f) - 1]["cache_bytes"]
            assert row["unbounded_latency_ratio"] == summary["unbounded"][f]["latency_ms"] / row["latency_ms"]
            assert row["unbounded_cache_ratio"] == summary["unbounded"][f]["cache_bytes"] / row["cache_bytes"]
            assert row["latency_vs_first"] == row["latency_ms"] / per["1"]["latency_ms"]
    assert summary["xstream_int4"]["3"]["unbounded_cache_ratio"] > 1
    assert "unbounded/this bytes" in printed
    # one policy a run: what the file holds stays
    assert bench.main([*argv, "--policies", "xstream_prune", "--resume"]) == 0
    third = json.loads(path.read_text())
    assert list(third["policies"]) == [*policies, "xstream_prune"]
    assert {k: third["policies"][k] for k in policies} == res["policies"]
    assert set(third["summary"]) == set(third["policies"])
    _check_floor(tmp_path, capsys, argv, third)


def _check_floor(tmp_path, capsys, argv, result):
    """``--floor``: a policy run with it gets its floor right after its stream; ``--resume
    --floor`` gives the kept policies without one theirs; per policy and report frame the floor
    of its products (step_products at the row's keys and the policy's camera keys) from the
    seconds the JSON records; a later run without --floor keeps them."""
    from xsv_jax.model import floor
    from xsv_jax.model.flops import stream_keys

    path = pathlib.Path(argv[argv.index("--json") + 1])
    capsys.readouterr()
    assert bench.main([*argv, "--policies", "sink_window", "--resume", "--floor"]) == 0
    assert set(json.loads(path.read_text())["floor"]["policies"]) == set(result["policies"]) | {"sink_window"}
    assert bench.main([*argv, "--policies", "unbounded", "--resume", "--floor"]) == 0  # nothing left to run
    printed = capsys.readouterr().out
    assert "this/floor" in printed and "floor measured after its stream" in printed
    res = json.loads(path.read_text())
    assert {k: res["policies"][k] for k in result["policies"]} == result["policies"]
    floors = res["floor"]["policies"]
    assert {n: f["measured"] for n, f in floors.items()} == {
        **{n: "later" for n in result["policies"]},
        "sink_window": "after its stream",
    }
    config, hw = ModelConfig.tiny(), (56, 84)
    for name, per in res["summary"].items():
        seconds = {
            d: {(*row[:5], tuple(row[5])): row[6] for row in rows} for d, rows in floors[name]["seconds"].items()
        }
        assert set(seconds) == {"float32", "bfloat16"} and all(s > 0 for by in seconds.values() for s in by.values())
        cache = bench.policy_cache(name, res["max_tokens"], res["pool_size"])
        for f, row in per.items():
            keys = res["policies"][name]["rows"][int(f) - 1]["keys_attended"]
            products = floor.step_products(config, hw, keys, stream_keys(config, cache, hw, int(f) - 1)[1])
            for dtype, field in (("float32", "floor_ms"), ("bfloat16", "floor_bf16_ms")):
                assert row[field] == pytest.approx(1e3 * floor.floor_seconds(products, seconds, dtype), rel=1e-12)
            assert row["over_floor"] == row["latency_ms"] / row["floor_ms"]
    assert bench.main([*argv, "--policies", "unbounded", "--resume"]) == 0
    assert json.loads(path.read_text())["floor"] == res["floor"]


def test_resume_refuses_other_settings_and_bad_report_frames(tmp_path, capsys):
    path = tmp_path / "bench.json"
    path.write_text(json.dumps({"schema": bench.SCHEMA, "frames": 4, "max_tokens": 1, "pool_size": 16, "policies": {}}))
    argv = ["--small", "--frames", "3", "--json", str(path), "--no-progress", "--policies", "unbounded"]
    assert bench.main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err.strip()
    assert "other settings: frames 4 (now 3)" in err and "\n" not in err
    path.write_text("{not json")
    assert bench.main([*argv, "--resume"]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert bench.main([*argv, "--report-frames", "0", "2"]) == 2
    assert "--report-frames must lie in [1, 3]" in capsys.readouterr().err


def _least_squares_at(frames, latency, f):
    """The least-squares line through (frames, latency) at f, in closed form."""
    xm, ym = sum(frames) / len(frames), sum(latency) / len(latency)
    sxx = sum((x - xm) ** 2 for x in frames)
    slope = sum((x - xm) * (y - ym) for x, y in zip(frames, latency)) / sxx if sxx else 0.0
    return ym + slope * (f - xm)


@hypothesis.settings(max_examples=50, deadline=None)
@hypothesis.given(st.data())
def test_trend_is_the_least_squares_line_over_the_reported_span(data):
    """summarize's trend_vs_first against the closed-form least-squares line through every
    frame's latency from the first report frame to the last."""
    n = data.draw(st.integers(1, 60))
    latency = data.draw(st.lists(st.floats(100.0, 200.0), min_size=n, max_size=n))  # ms, the fit stays > 0
    report = sorted(set(data.draw(st.lists(st.integers(1, n), min_size=1, max_size=4))))
    rows = [{"frame": i + 1, "latency_ms": x, "cache_bytes": 1} for i, x in enumerate(latency)]
    summary = bench.summarize({"report_frames": report, "policies": {"p": {"rows": rows}}})["p"]
    span = list(range(report[0], report[-1] + 1))
    at = lambda f: _least_squares_at(span, latency[report[0] - 1 : report[-1]], f)  # noqa: E731
    for f in report:
        assert summary[str(f)]["trend_vs_first"] == pytest.approx(at(f) / at(report[0]), rel=1e-6, abs=1e-9)
    assert summary[str(report[0])]["trend_vs_first"] == pytest.approx(1.0)


def test_helpers():
    assert bench.report_frames(1) == [1]
    assert bench.report_frames(10) == [1, 2, 4, 8, 10]
    assert bench.report_frames(8) == [1, 2, 4, 8]
    assert bench.policy_cache("xstream_prune", 100).quant is None
    assert bench.policy_cache("xstream_int4", 100).quant == "KCVT"
    assert bench.policy_cache("sliding_window", 100).policy == "sliding_window"
    for name in ("infinite", "ovggt"):  # the rolling-memory families with packed INT4 too
        assert bench.policy_cache(f"{name}_int4", 100).policy == name
        assert bench.policy_cache(f"{name}_int4", 100).quant == "KCVT"
        assert bench.policy_cache(name, 100).quant is None
    with pytest.raises(ValueError, match="unknown benchmark policy"):
        bench.policy_cache("lru", 100)


def test_bad_arguments(capsys):
    assert bench.main(["--small", "--size", "50", "50", "--json", "unused.json"]) == 2
    assert "multiples of 14" in capsys.readouterr().err
    assert bench.main(["--policies", "nope"]) == 2
