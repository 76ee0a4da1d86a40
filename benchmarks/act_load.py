"""Load test: 32 concurrent `/policy/{task}/act` clients for 60 s against a real `sdp serve`.

    .venv/bin/python benchmarks/act_load.py [--clients 32] [--seconds 60] [--warmup 5]

The server is the `sdp serve --no-worker` command in a subprocess, on a SQLite registry in a temp
data dir holding one task of the default ModelConfig (trained for 2 steps: latency does not depend
on the weights). Each client is a thread with its own keep-alive connection that posts one
observation after another (bodies encoded before the clock starts) and records every answer.
Goal (issue 13): 0 errors, p99 <= 3 x p50. Prints a Markdown table and writes
benchmarks/results/act_load.json. Exit status 1 if the goal is missed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402

from benchmarks.serving import build, free_port, obs_body  # noqa: E402
from service.db import upgrade  # noqa: E402
from service.registry import Registry  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "act_load.json"
TASK = "t0"


def start_serve(data_dir: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SDP_")}
    env.update({"PYTHONPATH": str(ROOT), "SDP_TORCH_THREADS": "1"})
    sdp = str(Path(sys.executable).parent / "sdp")
    cmd = [sdp, "serve", "--no-worker", "--port", str(port), "--data-dir", str(data_dir)]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 120
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"sdp serve exited with {proc.returncode}; see {data_dir}/serve.log")
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            time.sleep(0.3)
    proc.kill()
    raise RuntimeError(f"sdp serve on {base} did not start")


def percentile(sorted_xs: list[float], q: float) -> float:
    i = min(len(sorted_xs) - 1, max(0, round(q / 100 * (len(sorted_xs) - 1))))
    return sorted_xs[i]


def load(base: str, clients: int, seconds: float, warmup: float) -> dict[str, Any]:
    """Every client posts back to back for warmup + seconds; only answers that start after the
    warmup count."""
    bodies = [json.dumps(obs_body(i)).encode() for i in range(256)]
    headers = {"content-type": "application/json"}
    lat: list[list[float]] = [[] for _ in range(clients)]
    errors: list[list[str]] = [[] for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)
    t_start = t_end = 0.0

    def run(k: int) -> None:
        with httpx.Client(timeout=30) as c:
            c.get(f"{base}/healthz")  # connect before the clock starts
            barrier.wait()
            i = k
            while True:
                t0 = time.perf_counter()
                if t0 >= t_end:
                    return
                try:
                    r = c.post(f"{base}/policy/{TASK}/act", content=bodies[i % len(bodies)], headers=headers)
                    ok = r.status_code == 200 and len(r.json()["actions"]) > 0
                    problem = None if ok else f"{r.status_code}: {r.text[:120]}"
                except Exception as e:  # noqa: BLE001 - every failure is a result here
                    problem = f"{type(e).__name__}: {e}"
                t1 = time.perf_counter()
                if t0 >= t_start:
                    if problem is None:
                        lat[k].append(t1 - t0)
                    else:
                        errors[k].append(problem)
                i += clients

    threads = [threading.Thread(target=run, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    now = time.perf_counter()
    t_start, t_end = now + warmup, now + warmup + seconds
    barrier.wait()
    for t in threads:
        t.join()
    xs = sorted(x for per in lat for x in per)
    errs = [e for per in errors for e in per]
    p50, p99 = percentile(xs, 50), percentile(xs, 99)
    return {
        "clients": clients,
        "seconds": seconds,
        "requests": len(xs) + len(errs),
        "errors": len(errs),
        "error_examples": sorted(set(errs))[:5],
        "rps": len(xs) / seconds,
        "p50_ms": 1000 * p50,
        "p90_ms": 1000 * percentile(xs, 90),
        "p99_ms": 1000 * p99,
        "max_ms": 1000 * xs[-1],
        "mean_ms": 1000 * statistics.fmean(xs),
        "p99_over_p50": p99 / p50,
        "per_client_requests": [len(per) for per in lat],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clients", type=int, default=32)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--warmup", type=float, default=5.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="sdp-act-load-") as tmp:
        data_dir = Path(tmp) / "data"
        data_dir.mkdir()
        url = f"sqlite:///{data_dir / 'registry.db'}"
        upgrade(url)
        reg = Registry.from_url(url)
        try:
            outputs, parent = build(reg, "job-t0", TASK, 0)
            reg.register_stage("job-t0", outputs, {}, parent)
        finally:
            reg.dispose()
        proc, base = start_serve(data_dir)
        load_before = os.getloadavg()
        try:
            result = load(base, args.clients, args.seconds, args.warmup)
            result["loadavg_1m_before_after"] = [load_before[0], os.getloadavg()[0]]  # other tenants too
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    passed = result["errors"] == 0 and result["p99_over_p50"] <= 3.0
    result.update(
        {
            "goal": "0 errors and p99 <= 3 x p50",
            "passed": passed,
            "server": "sdp serve --no-worker (uvicorn, SQLite registry), SDP_TORCH_THREADS=1",
            "model": "default ModelConfig, one task",
            "host": {
                "machine": platform.machine(),
                "processor": platform.processor(),
                "cpus": os.cpu_count(),
            },
            "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
    )
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    rows = [
        ("clients", f"{result['clients']}"),
        ("duration", f"{result['seconds']:.0f} s (after {args.warmup:.0f} s warmup)"),
        ("requests", f"{result['requests']}"),
        ("errors", f"{result['errors']}"),
        ("throughput", f"{result['rps']:.1f} req/s"),
        ("p50", f"{result['p50_ms']:.1f} ms"),
        ("p90", f"{result['p90_ms']:.1f} ms"),
        ("p99", f"{result['p99_ms']:.1f} ms"),
        ("max", f"{result['max_ms']:.1f} ms"),
        ("p99 / p50", f"{result['p99_over_p50']:.2f} (goal <= 3)"),
        ("goal met", "yes" if passed else "NO"),
    ]
    print("| measure | value |\n|---|---|")
    for name, value in rows:
        print(f"| {name} | {value} |")
    print(f"\nJSON: {OUT.relative_to(ROOT)}")
    if result["error_examples"]:
        print("errors:", *result["error_examples"], sep="\n  ")
    sys.exit(0 if passed else 1)


if __name__ == "__main__":
    main()
