"""Where a served /act request's CPU goes, and the concurrency ratio that sets as a ceiling (issue 17, P5).

    .venv/bin/python benchmarks/serving_anatomy.py [--clients 16] [--requests 384] [--repeats 3]

One uvicorn server on a one-task registry (task t0, the default ModelConfig, built as
benchmarks/serving.py builds it), measured in one run:

1. **Rows.** In-process `predict_action` at batch sizes 1 to 16: ms per row. A micro-batch can save
   no more than this curve allows. Rows are computed in tiles (3 on AVX2), so the gain stops growing
   once a batch has a few rows.
2. **CPU per request, by thread.** Each server thread's CPU time, read from /proc/<pid>/task/*/stat
   (Linux only) around a serial run and a `--clients` run. The groups are: the event loop (the main
   thread: HTTP, FastAPI, JSON, validation), the batchers (OS name `sdp-batcher`, the model), the
   alias readers (`sdp-alias-read`, the registry query), and the rest.
3. **Batches.** The sizes the batchers formed during the concurrent runs, from /metrics' histogram
   before and after.
4. **The ceiling.** Cores ÷ server CPU per request under load is the request rate if every core
   were busy. Divided by the serial rate, it is the highest concurrency ratio this server can reach
   on this host. The measured ratio is then that ceiling times the share of the cores the server kept
   busy.

Prints tables and writes benchmarks/results/serving_anatomy.json.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import torch  # noqa: E402

from benchmarks import serving  # noqa: E402
from service.db import upgrade  # noqa: E402
from service.registry import Registry  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "serving_anatomy.json"
BATCHES = (1, 2, 3, 4, 6, 8, 12, 16)
GROUPS = ("event loop", "batchers", "alias readers", "other")


def row_costs(policy: Any, reps: int) -> dict[int, float]:
    """Median ms per row of predict_action at each batch size (one thread, inference mode)."""
    one = serving.obs_tensors(serving.obs_body(0))
    out = {}
    with torch.inference_mode():
        for n in BATCHES:
            obs = {k: v.expand(n, *v.shape[1:]).contiguous() for k, v in one.items()}
            times = []
            for r in range(reps + 3):
                t0 = time.perf_counter()
                policy.predict_action(obs, "t0", generator=torch.Generator().manual_seed(r))
                times.append(time.perf_counter() - t0)
            out[n] = statistics.median(times[3:]) * 1e3 / n
    return out


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds so far of each thread of `pid`, by group (see the module docstring)."""
    tick = os.sysconf("SC_CLK_TCK")
    out = dict.fromkeys(GROUPS, 0.0)
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
        except FileNotFoundError:  # the thread ended between the listing and the read
            continue
        cpu = (int(fields[11]) + int(fields[12])) / tick  # utime + stime
        if int(tid) == pid:
            group = "event loop"
        elif name.startswith("sdp-batcher"):
            group = "batchers"
        elif name.startswith("sdp-alias"):
            group = "alias readers"
        else:
            group = "other"
        out[group] += cpu
    return out


def batch_counts(base: str) -> dict[float, float]:
    """Cumulative batch counts by histogram bound (le) of task t0, from /metrics."""
    out = {}
    for line in httpx.get(f"{base}/metrics", timeout=30).text.splitlines():
        if line.startswith("sdp_batch_size_bucket") and 'task="t0"' in line:
            le = line.split('le="', 1)[1].split('"', 1)[0]
            out[float("inf") if le == "+Inf" else float(le)] = float(line.rsplit(" ", 1)[1])
    return out


def measure(proc: Any, base: str, requests: int, clients: int) -> dict[str, Any]:
    """One throughput run: requests/s, the load generator's CPU, and the server's CPU by group."""
    before, b0 = thread_cpu(proc.pid), batch_counts(base)
    run = serving.throughput(base, "t0", requests, clients)
    after, b1 = thread_cpu(proc.pid), batch_counts(base)
    n = requests // clients * clients
    per_req = {g: (after[g] - before[g]) / n * 1e3 for g in GROUPS}
    return {
        "requests": n,
        "rps": run.rps,
        "client_core_ms": run.client_core_ms,
        "server_core_ms": per_req,
        "server_core_ms_total": sum(per_req.values()),
        "batches": {str(le): b1[le] - b0.get(le, 0.0) for le in b1},
    }


def batch_shares(runs: list[dict[str, Any]]) -> tuple[float, dict[str, float]]:
    """The number of batches over the runs, and the share of them in each histogram bucket."""
    totals: dict[str, float] = {}
    for r in runs:
        for le, c in r["batches"].items():
            totals[le] = totals.get(le, 0.0) + c
    bounds = sorted(totals, key=float)
    shares, prev = {}, 0.0
    n = totals[bounds[-1]]
    for le in bounds:
        shares[le] = (totals[le] - prev) / n
        prev = totals[le]
    return n, shares


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=16, help="concurrent clients of the loaded runs")
    ap.add_argument("--requests", type=int, default=384, help="requests per throughput run")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds of serial and loaded runs")
    ap.add_argument("--reps", type=int, default=15, help="in-process calls per batch size")
    args = ap.parse_args()
    if not sys.platform.startswith("linux"):
        raise SystemExit("serving_anatomy reads per-thread CPU from /proc: Linux only")
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="sdp-bench-anatomy-"))
    url = f"sqlite:///{tmp / 'one.db'}"
    upgrade(url)
    reg = Registry.from_url(url)
    outputs, parent = serving.build(reg, "job-t0", "t0", 0)
    reg.register_stage("job-t0", outputs, {}, parent)
    policy, _ = reg.task_policy("t0")
    rows = row_costs(policy, args.reps)

    proc, base = serving.start_server(url, tmp / "data", 1)
    serial: list[dict[str, Any]] = []
    loaded: list[dict[str, Any]] = []
    try:
        with httpx.Client(timeout=60) as c:
            for _ in range(20):
                c.post(f"{base}/policy/t0/act", json=serving.obs_body(0)).raise_for_status()
        serving.throughput(base, "t0", args.requests, args.clients)  # every batcher thread started
        for _ in range(args.repeats):
            serial.append(measure(proc, base, args.requests // 2, 1))
            loaded.append(measure(proc, base, args.requests, args.clients))
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        reg.dispose()

    cores = os.cpu_count() or 1
    med = lambda runs, key: statistics.median(r[key] for r in runs)  # noqa: E731
    s_rps, l_rps = med(serial, "rps"), med(loaded, "rps")
    l_cpu = med(loaded, "server_core_ms_total")
    client_ms = med(loaded, "client_core_ms")
    ceiling_rps = cores * 1e3 / (l_cpu + client_ms)  # every core busy with the server and its clients
    n_batches, shares = batch_shares(loaded)
    served = sum(r["requests"] for r in loaded)
    busy = l_rps * (l_cpu + client_ms) / 1e3 / cores

    print(
        "\n## predict_action per row, in process (1 thread)\n\n| batch | ms per row | vs batch 1 |\n|---|---|---|"
    )
    for n, ms in rows.items():
        print(f"| {n} | {ms:.2f} | {ms / rows[1]:.2f} |")
    print(f"\n## server CPU per request (core-ms), median of {args.repeats} rounds\n")
    print(
        "| run | req/s | "
        + " | ".join(GROUPS)
        + " | total | client |\n|---|---|"
        + "---|" * (len(GROUPS) + 2)
    )
    for label, runs in (("serial", serial), (f"{args.clients} clients", loaded)):
        cells = " | ".join(f"{statistics.median(r['server_core_ms'][g] for r in runs):.2f}" for g in GROUPS)
        print(
            f"| {label} | {med(runs, 'rps'):.1f} | {cells} | {med(runs, 'server_core_ms_total'):.2f} | "
            f"{med(runs, 'client_core_ms'):.2f} |"
        )
    print(
        f"\n## batches under {args.clients} clients: {n_batches:.0f} batches for {served} requests "
        f"(mean {served / n_batches:.2f} rows)\n\n| rows <= | share |\n|---|---|"
    )
    for le, share in shares.items():
        if share > 0:
            print(f"| {le} | {share:.1%} |")
    print(
        f"\n## the ceiling\n\n{cores} cores / {l_cpu + client_ms:.2f} core-ms a request (server {l_cpu:.2f} + "
        f"load generator {client_ms:.2f}) = {ceiling_rps:.0f} req/s if every core were busy: "
        f"{ceiling_rps / s_rps:.2f}x the serial {s_rps:.1f} req/s. Measured: {l_rps:.1f} req/s = "
        f"{l_rps / s_rps:.2f}x, with the cores {busy:.0%} busy."
    )
    result = {
        "row_ms": {str(n): ms for n, ms in rows.items()},
        "serial": serial,
        "loaded": loaded,
        "medians": {
            "serial_rps": s_rps,
            "loaded_rps": l_rps,
            "loaded_server_core_ms": l_cpu,
            "loaded_client_core_ms": client_ms,
            "serial_server_core_ms": med(serial, "server_core_ms_total"),
        },
        "mean_batch_rows": served / n_batches,
        "batch_shares": shares,
        "ceiling_rps": ceiling_rps,
        "ceiling_over_serial": ceiling_rps / s_rps,
        "measured_over_serial": l_rps / s_rps,
        "cores_busy": busy,
        "config": vars(args),
        "machine": serving.machine(),
    }
    serving.write_result(result, OUT)


if __name__ == "__main__":
    main()
