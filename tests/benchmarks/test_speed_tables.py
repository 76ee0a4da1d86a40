"""docs/results.md's speed section (benchmarks/tables/speed.py), from the benchmarks' JSON."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.tables.speed import speed_section


def test_the_section_marks_each_goal_from_the_recorded_ratios(tmp_path: Path) -> None:
    machine = {"cpu": "AMD EPYC", "kernels": "native-vec-v2"}
    (tmp_path / "moe_dispatch.json").write_text(
        json.dumps(
            {
                "machine": machine,
                "ratios": {"pool_64_over_8": 1.5, "sdp8_over_dense": 1.1, "sdp8_over_flop_bound": 3.4},
                "rows": [{"model": "sdp-8 torch", "ms": 60.0}, {"model": "sdp-8", "ms": 7.5}],
                "memory_bound_ms": {"sdp-8": 4.0, "sdp-64": 9.0},
                "read_bandwidth_gbs": 21.0,
            }
        )
    )
    (tmp_path / "train_throughput.json").write_text(
        json.dumps({"cpu_model": "AMD EPYC", "cpu_capability": "AVX2", "best_sdp_over_best_dense": 0.82})
    )
    text = "\n".join(speed_section(tmp_path))
    assert "| P1 pool 64 ÷ pool 8, batch 1 | 1.50 | ≤ 1.05 | no |" in text
    assert "| P2 SDP-8 ÷ dense (same active parameters), batch 1 | 1.10 | ≤ 1.15 | yes |" in text
    assert "| P3 SDP-8 ÷ its FLOP bound | 3.40 | ≤ 3 | no |" in text
    assert (
        "| training samples/s, best SDP ÷ best dense | 0.82 | ≥ 0.8 | yes | `train_throughput`, AMD EPYC, AVX2 |"
        in text
    )
    assert "| torch | 60.00 |" in text and "| default (fused step) | 7.50 |" in text
    assert "HTTP" not in text  # no serving.json: its rows are left out, not invented
    assert "is at least 9.00 / 7.50 = **1.20**" in text
    assert "`python benchmarks/moe_dispatch.py --rounds 10`" in text


def test_no_recorded_run_gives_no_section(tmp_path: Path) -> None:
    assert speed_section(tmp_path) == []


def test_the_serving_medians_are_quoted_with_the_load_generators_cost(tmp_path: Path) -> None:
    medians = {
        "inproc_p50_s": 0.006,
        "http_p50_s": 0.0078,
        "http_p50_httpx_s": 0.009,
        "serial_rps": 128.0,
        "concurrent_rps": 270.0,
        "serial_client_core_ms": 0.2,
        "concurrent_client_core_ms": 0.1,
    }
    (tmp_path / "serving.json").write_text(
        json.dumps(
            {
                "machine": {"cpu": "AMD EPYC", "kernels": "native-vec-v2"},
                "ratios": {"http_over_inproc_p50": 1.3, "concurrent_over_serial_throughput": 2.11},
                "medians": medians,
                "config": {"clients": 16},
            }
        )
    )
    text = "\n".join(speed_section(tmp_path))
    assert "| P5 throughput, 16 clients ÷ serial, HTTP | 2.11 | ≥ 2.5 | no |" in text
    assert "/act p50 7.80 ms against 6.00 ms in-process (from httpx, 9.00 ms)" in text
    assert "128 requests/s one at a time, 270 with 16 clients" in text
    assert "0.20 and 0.10 core-ms" in text


def test_float16_experts_are_reported_beside_float32_where_recorded(tmp_path: Path) -> None:
    ratios = {
        "pool_64_over_8": 1.6,
        "pool_64_over_8_f16": 1.16,
        "sdp-8_f16_over_f32": 1.0,
        "sdp-64_f16_over_f32": 0.72,
        "dense_f16_over_f32": 1.15,
    }
    rows = [
        {"model": m, "ms": ms}
        for m, ms in (("sdp-8", 6.6), ("sdp-8 f16", 6.6), ("sdp-64", 10.6), ("sdp-64 f16", 7.7))
    ]
    (tmp_path / "moe_dispatch.json").write_text(json.dumps({"ratios": ratios, "rows": rows}))
    text = "\n".join(speed_section(tmp_path))
    assert (
        "pool 64 ÷ pool 8 **1.16** against 1.60 in float32 (same run); sdp-64 7.70 ms against 10.60 (0.72x)"
        in text
    )
    assert "| f16 |" not in text  # not a step of the fused path's history
    assert "Through HTTP" not in text and "Rollouts" not in text  # not recorded: not invented
    for name, newest in (("serving_float16", 1.21), ("serving", 1.35)):
        body = {"ratios": {"newest_over_first_task_p50": newest, "concurrent_over_serial_throughput": 2.3}}
        (tmp_path / f"{name}.json").write_text(json.dumps(body))
    run = {"success_rate": 0.94, "n_episodes": 50}
    (tmp_path / "expert_dtype.json").write_text(
        json.dumps(
            {"tasks": {"can": {"float32": run, "float16": {**run, "success_rate": 0.92}, "same_outcome": 47}}}
        )
    )
    text = "\n".join(speed_section(tmp_path))
    assert "the newest of 16 tasks ÷ the first: 1.21 against 1.35" in text
    assert "can 0.94 -> 0.92 (47/50 episodes with the same outcome)" in text
