"""docs/results.md's speed section (issue 17): the inference and training goals, from the JSON that
benchmarks/moe_dispatch.py, serving.py, stage_steps.py and train_throughput.py write."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[1] / "results"

# (label, file, how to read the ratio, goal as text, passes)
GOALS: list[tuple[str, str, tuple[str, ...], str, Any]] = [
    ("P1 /act p50, newest of 16 tasks (68 experts a layer) ÷ first, HTTP", "serving", ("ratios", "newest_over_first_task_p50"), "≤ 1.05", lambda r: r <= 1.05),
    ("P1 pool 64 ÷ pool 8, batch 1", "moe_dispatch", ("ratios", "pool_64_over_8"), "≤ 1.05", lambda r: r <= 1.05),
    ("P2 SDP-8 ÷ dense (same active parameters), batch 1", "moe_dispatch", ("ratios", "sdp8_over_dense"), "≤ 1.15", lambda r: r <= 1.15),
    ("P3 SDP-8 ÷ its FLOP bound", "moe_dispatch", ("ratios", "sdp8_over_flop_bound"), "≤ 3", lambda r: r <= 3),
    ("SDP-8 ÷ max(FLOP, memory) bound", "moe_dispatch", ("ratios", "sdp8_over_roofline"), "(reported)", None),
    ("P5 throughput, 16 clients ÷ serial, HTTP", "serving", ("ratios", "concurrent_over_serial_throughput"), "≥ 2.5", lambda r: r >= 2.5),
    ("/act p50 ÷ in-process predict p50, HTTP", "serving", ("ratios", "http_over_inproc_p50"), "≤ 1.3", lambda r: r <= 1.3),
    ("/act p50, 16 tasks ÷ 1 task, HTTP", "serving", ("ratios", "many_tasks_over_one_task_p50"), "≤ 1.05", lambda r: r <= 1.05),
    ("training samples/s, best SDP ÷ best dense", "train_throughput", ("best_sdp_over_best_dense",), "≥ 0.8", lambda r: r >= 0.8),
    ("transfer step ÷ base step (issue 12)", "stage_steps", ("transfer_over_base",), "≤ 0.7", lambda r: r <= 0.7),
]  # fmt: skip

COMMANDS = {
    "moe_dispatch": "python benchmarks/moe_dispatch.py --rounds 10",
    "serving": "python benchmarks/serving.py",
    "train_throughput": "python benchmarks/train_throughput.py --rounds 3 --steps 5 --threads 2",
    "stage_steps": "python benchmarks/stage_steps.py --rounds 4 --steps 6 --threads 2",
}


def _machine(d: dict[str, Any]) -> str:
    m = d.get("machine") or {}
    cpu = m.get("cpu") or d.get("cpu_model") or "?"
    return f"{cpu}, {m.get('kernels') or d.get('cpu_capability') or ''}".rstrip(", ")


def speed_section(folder: Path = RESULTS) -> list[str]:
    """Markdown lines for the recorded runs in `folder` (the goals whose JSON exists), or none."""
    runs = {
        n: json.loads((folder / f"{n}.json").read_text()) for n in COMMANDS if (folder / f"{n}.json").exists()
    }
    if not runs:
        return []
    out = [
        "## Speed: inference and training (issue 17)",
        "",
        "Ratios measured side by side in one run of each benchmark (the host is shared and noisy: rerunning",
        "moved some by 10-20%). Batch-1 latency is one action chunk (10 DDIM steps) on 1 torch thread.",
        "",
        "| Measure | Ratio | Goal | Met | Benchmark, host |",
        "|---|---|---|---|---|",
    ]
    for label, name, path, goal, ok in GOALS:
        if name not in runs:
            continue
        value: Any = runs[name]
        for k in path:
            value = value.get(k) if isinstance(value, dict) else None
        if value is None:
            continue
        met = "—" if ok is None else ("yes" if ok(value) else "no")
        out.append(f"| {label} | {value:.2f} | {goal} | {met} | `{name}`, {_machine(runs[name])} |")
    out += ["", "Commands: " + "; ".join(f"`{COMMANDS[n]}`" for n in runs), ""]
    sv = (runs.get("serving") or {}).get("medians") or {}
    if "serial_rps" in sv and "http_p50_httpx_s" in sv:
        out += [
            f"Serving, the medians behind those ratios: /act p50 {sv['http_p50_s'] * 1e3:.2f} ms against"
            f" {sv['inproc_p50_s'] * 1e3:.2f} ms in-process (from httpx, {sv['http_p50_httpx_s'] * 1e3:.2f} ms);"
            f" {sv['serial_rps']:.0f} requests/s one at a time, {sv['concurrent_rps']:.0f} with"
            f" {runs['serving']['config']['clients']} clients. The load generator (benchmarks/loadgen.py)"
            f" used {sv['serial_client_core_ms']:.2f} and {sv['concurrent_client_core_ms']:.2f} core-ms a"
            " request of the same 2 cores.",
            "",
        ]
    md = runs.get("moe_dispatch")
    if md:
        rows = {r["model"]: r["ms"] for r in md.get("rows", [])}
        bound, sdp8 = md.get("memory_bound_ms", {}).get("sdp-64"), rows.get("sdp-8")
        if bound and sdp8:
            out += [
                f"P1's floor on this host: at batch 1, sdp-64 must read its experts' weights, {bound:.2f} ms at"
                f" the measured read bandwidth ({md['read_bandwidth_gbs']:.1f} GB/s), so pool 64 ÷ pool 8 is at"
                f" least {bound:.2f} / {sdp8:.2f} = **{bound / sdp8:.2f}** while sdp-8 takes {sdp8:.2f} ms; 1.05"
                " needs fewer bytes per expert (float16 experts, below, halve them).",
                "",
            ]
        out += _float16(md, rows, folder, runs.get("serving"))
        steps = [k for k in rows if k.startswith("sdp-8 ") and not k.endswith(" f16")] + ["sdp-8"]
        out += [
            "What each change of the inference path bought on sdp-8 (ms per chunk, batch 1, one run):",
            "",
            "| Path | ms |",
            "|---|---|",
            *[f"| {k.removeprefix('sdp-8 ') if k != 'sdp-8' else 'default (fused step)'} | {rows[k]:.2f} |" for k in steps],
            "",
        ]  # fmt: skip
    return out


def _float16(
    md: dict[str, Any], rows: dict[str, float], folder: Path, serving: dict[str, Any] | None
) -> list[str]:
    """The opt-in float16 experts (SDP_EXPERT_DTYPE): moe_dispatch's f16 arms, serving_float16.json
    beside serving.json, and expert_dtype.json's rollouts, where recorded."""
    r = md.get("ratios", {})
    if "pool_64_over_8_f16" not in r:
        return []
    text = (
        "Float16 experts (opt-in, `SDP_EXPERT_DTYPE=float16`; exact to the float32 kernel on the rounded"
        f" weights): pool 64 ÷ pool 8 **{r['pool_64_over_8_f16']:.2f}** against {r['pool_64_over_8']:.2f} in"
        f" float32 (same run); sdp-64 {rows['sdp-64 f16']:.2f} ms against {rows['sdp-64']:.2f}"
        f" ({r['sdp-64_f16_over_f32']:.2f}x), sdp-8 {r['sdp-8_f16_over_f32']:.2f}x, dense"
        f" {r['dense_f16_over_f32']:.2f}x."
    )
    f16 = folder / "serving_float16.json"
    if f16.exists() and serving:
        a, b = json.loads(f16.read_text())["ratios"], serving["ratios"]
        text += (
            f" Through HTTP, the newest of 16 tasks ÷ the first: {a['newest_over_first_task_p50']:.2f} against"
            f" {b['newest_over_first_task_p50']:.2f} (`serving.py --expert-dtype float16`, run beside the"
            f" float32 one); 16 clients ÷ serial {a['concurrent_over_serial_throughput']:.2f}."
        )
    ed = folder / "expert_dtype.json"
    if ed.exists():
        tasks = json.loads(ed.read_text())["tasks"]
        cells = [
            f"{t} {v['float32']['success_rate']:.2f} -> {v['float16']['success_rate']:.2f}"
            f" ({v['same_outcome']}/{v['float32']['n_episodes']} episodes with the same outcome)"
            for t, v in tasks.items()
        ]
        text += (
            " Rollouts on the same episodes, float32 -> float16 (`benchmarks/expert_dtype.py`): "
            + "; ".join(cells)
            + "."
        )
    return [text, ""]
