"""The side-by-side benchmark's torch-free parts: the xsv_jax runner in smoke mode and the driver's report.

The reference runner needs torch and a reference checkout, so it is not run here; its JSON
has the same schema, which the driver checks with ``_common.validate_run``.
"""

import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import _common  # noqa: E402
import side_by_side  # noqa: E402

pytestmark = pytest.mark.slow  # the slow tier: the kernel and side-by-side benchmark smoke runs (make test-all)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sbs") / "run.json"
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "_xsv_runner.py"),
        "--tiny",
        "--frames-count",
        "2",
        "--size",
        "28",
        "28",
        "--policy",
        "xstream_int4",
        "--scan-chunk",
        "2",
        "--out",
        str(out),
        "--outputs",
        str(out.with_suffix(".npz")),
    ]
    subprocess.run(cmd, check=True, cwd=ROOT, env=_common.xsv_env())
    return dict(json.loads(out.read_text()), outputs_file=str(out.with_suffix(".npz")))


def test_xsv_runner_writes_the_run_schema(smoke_run):
    _common.validate_run(smoke_run)
    assert smoke_run["impl"] == "xsv_jax" and smoke_run["frames"] == 2
    assert smoke_run["tokens_per_frame"] == 9  # 2 x 2 patches + 5 special tokens
    assert smoke_run["max_tokens"] == 4 * 9  # default budget: 4 frames' tokens
    assert all(t > 0 for t in smoke_run["latency_s"])
    assert len(smoke_run["cpu_s"]) == 2 and smoke_run["last10_cpu_median_s"] > 0
    assert set(smoke_run["components_s"]) == set(_common.COMPONENTS), smoke_run["components_note"]
    assert smoke_run["peak_rss_bytes"] > 0
    assert smoke_run["step_temp_bytes"] > 0  # the compiled step's XLA temporaries
    assert smoke_run["scan_chunk"] == 2 and smoke_run["scan_s_per_frame"] > 0


def test_driver_compares_and_formats(smoke_run):
    ref = dict(smoke_run, impl="reference")
    entry = {"reference": ref, "xsv_jax": smoke_run, "ratio_ref_over_ours": side_by_side.compare(ref, smoke_run)}
    assert entry["ratio_ref_over_ours"]["last10"] == pytest.approx(1.0)
    # the whole video: the reference's mean step against xsv_jax's stream_scan
    mean_step = sum(smoke_run["latency_s"]) / 2
    assert entry["ratio_ref_over_ours"]["video"] == pytest.approx(mean_step / smoke_run["scan_s_per_frame"])
    table = side_by_side.format_table({"policies": {"xstream_int4": entry}})
    assert len(table.splitlines()) == 2 + 3
    assert "ref/ours" in table and "global" in table


def test_validate_run_rejects_a_short_latency_list(smoke_run):
    bad = dict(smoke_run, latency_s=smoke_run["latency_s"][:1])
    with pytest.raises(ValueError, match="one entry per frame"):
        _common.validate_run(bad)


def test_runner_saves_outputs_and_the_driver_compares_them(smoke_run, tmp_path):
    import numpy as np

    saved = np.load(smoke_run["outputs_file"])
    assert saved["pose_enc"].shape == saved["scan_pose_enc"].shape == (2, 9)
    assert saved["depth"].shape == saved["scan_depth"].shape == (2, 28, 28)
    assert saved["world_points"].shape == saved["scan_world_points"].shape == (2, 28, 28, 3)
    # a stand-in for the reference's file: our stream's outputs, one of them perturbed
    ref = {k: saved[k] for k in _common.OUTPUTS}
    ref["depth"] = ref["depth"] * 1.01
    np.savez(tmp_path / "ref.npz", **ref)
    errs = side_by_side.agreement(tmp_path / "ref.npz", pathlib.Path(smoke_run["outputs_file"]))
    assert set(errs) == {"step_vs_reference", "scan_vs_reference", "scan_vs_step"}
    assert errs["step_vs_reference"]["pose_enc"] == 0.0
    assert errs["step_vs_reference"]["depth"] == pytest.approx(0.01 / 1.01, rel=1e-4)
    assert all(e < 1e-5 for e in errs["scan_vs_step"].values())  # the scan equals the stream
    text = side_by_side.format_agreement({"policies": {"xstream_int4": {"agreement": errs}}})
    assert len(text.splitlines()) == 2 + 3 and "scan_vs_step" in text


def test_kernel_benchmark_times_every_kernel_and_sums_a_step():
    import kernels

    cmd = [sys.executable, str(ROOT / "benchmarks" / "kernels.py"), "--worker", "jax", "--quick"]
    done = subprocess.run(cmd, check=True, cwd=ROOT, env=_common.xsv_env(), capture_output=True, text=True)
    run = json.loads(done.stdout.strip().splitlines()[-1])
    assert run["schema"] == kernels.SCHEMA and run["impl"] == "jax"
    assert set(run["kernels"]) == set(kernels.kernel_shapes(quick=True))
    assert all(k["ms"] > 0 and k["rate"] > 0 for k in run["kernels"].values())
    # a torch round twice as slow on every kernel: ratio 2; a step of 2 qkv GEMMs and 3 attentions
    slow = dict(run, impl="torch", kernels={n: dict(k, ms=2 * k["ms"]) for n, k in run["kernels"].items()})
    summary = kernels.summarize([{"jax": run, "torch": slow}], per_frame={"step": {"gemm_qkv": 2, "attention_9": 3}})
    assert summary["kernels"]["gemm_fc1"]["torch_over_jax"] == pytest.approx(2.0)
    ours = (2 * run["kernels"]["gemm_qkv"]["ms"] + 3 * run["kernels"]["attention_9"]["ms"]) / 1e3
    assert summary["per_frame_s"]["step"] == pytest.approx({"jax": ours, "torch": 2 * ours})
    table = kernels.format_table(summary)
    assert "torch/ours" in table and "attention_9" in table and "step: jax" in table


def test_cache_ops_benchmark_times_every_component(tmp_path):
    import cache_ops

    out = tmp_path / "cache_ops.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "cache_ops.py"), "--quick", "--json", str(out)]
    done = subprocess.run(cmd, check=True, cwd=ROOT, env=_common.xsv_env(), capture_output=True, text=True)
    assert "overhead" in done.stdout
    result = json.loads(out.read_text())
    assert result["schema"] == cache_ops.SCHEMA
    rows = {(r["policy"], r["fill"]) for r in result["rows"]}
    assert rows == {(p, f) for p in ("xstream_prune", "xstream_int4") for f in ("room", "full")}
    for row in result["rows"]:
        room = row["fill"] == "room"
        for family in ("global", "camera"):
            t = row[family]
            assert all(t[c] >= 0 for c in cache_ops.COMPONENTS) and t["layer_step"] > 0
            assert (t["length"] < t["store"]) if room else (t["length"] == t["store"]), (row["fill"], family)
        assert row["per_frame_ms"]["overhead"] == pytest.approx(
            row["per_frame_ms"]["layer_step"] - row["per_frame_ms"]["attention"]
        )
