"""Latency of the dashboard's endpoints on a registry of 8 tasks with 64 experts per MoE layer.

    .venv/bin/python benchmarks/dashboard.py [--calls 50] [--layers 4] [--database-url URL] [--browser 10]

The registry is real but untrained: a base stage (task t0, 8 experts per layer) and 7 continual
stages (8 new experts each), registered through Registry.register_stage with their golden checks;
3 evaluations per task (the last with a routing trace of 50 policy calls from TaskPolicy.trace);
24 finished learn jobs with full 5000-point loss histories, 2 running and 2 failed. Each endpoint is
called through the app (FastAPI TestClient, so routing, validation and JSON encoding count), after
3 warm-up calls. With `--browser N`, the page is also loaded N times (after one warm-up load) in
headless chromium (Debian's chromium and chromedriver, as the browser test) from the app under
uvicorn: the time from navigation start until vega-embed has drawn every chart (the charts are drawn
in the browser from the JSON views). Prints a Markdown table and writes
benchmarks/results/dashboard.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import uvicorn  # noqa: E402
from fastapi import FastAPI  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from sqlalchemy import update  # noqa: E402

from sdp.artifacts import export_stage  # noqa: E402
from sdp.bundle import TaskPolicy  # noqa: E402
from sdp.config import ModelConfig, TaskSpec  # noqa: E402
from sdp.data.dataset import WindowDataset  # noqa: E402
from sdp.data.synthetic import OBS_DIMS, synthetic_demos  # noqa: E402
from sdp.normalizer import Normalizer  # noqa: E402
from sdp.sim.evaluate import EpisodeResult, EvalResult  # noqa: E402
from sdp.stages import Stage, add_task  # noqa: E402
from sdp.usage import compute_usage  # noqa: E402
from service.app import create_app  # noqa: E402
from service.db import upgrade, write_session  # noqa: E402
from service.models import Job  # noqa: E402
from service.registry import Registry  # noqa: E402
from service.settings import Settings  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "dashboard.json"
N_TASKS, BASE_EXPERTS, NEW_EXPERTS = 8, 8, 8  # 8 + 7 * 8 = 64 experts per layer
TRACE_CALLS = 50


def build(reg: Registry, n_layers: int) -> None:
    cfg = ModelConfig(
        n_layer=n_layers,
        n_emb=32,
        n_head=2,
        expert_hidden=32,
        n_experts=BASE_EXPERTS,
        n_new_experts=NEW_EXPERTS,
        num_inference_steps=2,
    )
    rng = np.random.default_rng(0)
    for k in range(N_TASKS):
        task, job = f"t{k}", f"learn-t{k}"
        policy, lib = reg.build_policy_for_stage(task, "auto", cfg)
        spec = TaskSpec(task, dict(OBS_DIMS))
        ds = WindowDataset(synthetic_demos(k, 4, 30).episodes, spec, policy.cfg)
        n_new = BASE_EXPERTS if lib.mode == "base" else NEW_EXPERTS
        ids = reg.allocate_expert_ids(job, n_new)
        add_task(
            policy, spec, Stage(lib.mode), {task: Normalizer.fit(*ds.frames())}, new_expert_ids=ids, seed=k
        )
        compute_usage(policy, task, ds, n_windows=256)
        reg.register_stage(job, export_stage(policy, lib.mode, [task], ids), {}, lib.parent_trunk)
        # evaluations: two without a trace, one with a trace of TRACE_CALLS policy calls
        tp = TaskPolicy(reg.task_policy(task)[0], task)
        ep = synthetic_demos(k, 1, TRACE_CALLS + 2, seed=5).episodes[0]
        trace = []
        for i in range(TRACE_CALLS):
            hist = {key: a[i : i + policy.cfg.n_obs_steps] for key, a in ep.obs.items()}
            trace.append({"step": 8 * i, **tp.trace(hist)})
        for e in range(3):
            eps = [EpisodeResult(i, i, bool(rng.random() < 0.7), 300, 1.0) for i in range(50)]
            res = EvalResult(task, eps, e, 400, 1, 10.0, trace=trace if e == 2 else None)
            reg.add_evaluation(f"eval-{task}-{e}", task, 1, res.to_dict())
        print(f"registered {task} ({lib.mode})", file=sys.stderr)
    history = [{"step": s, "loss": 1.0 / (1 + s / 100)} for s in range(5000)]
    jobs = []
    for n in range(28):
        j = reg.create_job("learn", f"t{n % N_TASKS}", {"mode": "continual", "steps": 5000})
        reg.mark_running(j)
        reg.update_progress(j, {"step": 2500, "total_steps": 5000, "loss": 0.05, "eta_s": 60})
        if n < 24:
            reg.finish_job(j, "succeeded", {"ok": True})
        elif n < 26:
            reg.finish_job(j, "failed", error="RuntimeError: simulated failure\n" * 20)
        jobs.append(j)
    with write_session(reg.session_factory) as s:  # full-length loss histories, written directly
        s.execute(update(Job).where(Job.id.in_(jobs)).values(history=history))


def endpoints(n_layers: int, trace_eval: int) -> list[str]:
    last = n_layers - 1
    api = [
        "/dashboard/api/overview",
        "/dashboard/api/tasks",
        "/dashboard/api/usage?layer=0",
        f"/dashboard/api/usage?layer={last}",
        "/dashboard/api/skills",
        f"/dashboard/api/skills?evaluation={trace_eval}&layer={last}",
        "/dashboard/api/continual",
        "/dashboard/api/pool?layer=0",
        "/dashboard/api/jobs",
    ]
    html = [f"/dashboard/views/{v}" for v in ("tasks", "usage", "skills", "continual", "pool", "jobs")]
    return [*api, *html, "/dashboard"]


def measure(client: TestClient, path: str, calls: int) -> dict:
    for _ in range(3):
        r = client.get(path)
        assert r.status_code == 200, (path, r.status_code, r.text[:200])
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        r = client.get(path)
        times.append(1000 * (time.perf_counter() - t0))
        assert r.status_code == 200
    times.sort()
    return {
        "endpoint": path,
        "calls": calls,
        "median_ms": statistics.median(times),
        "p95_ms": times[min(int(0.95 * calls), calls - 1)],
        "max_ms": times[-1],
        "bytes": len(r.content),
    }


# resolves with performance.now() (ms since navigation start) once every chart container holds a drawing
ALL_DRAWN = """
var done = arguments[arguments.length - 1];
(function check() {
  var all = document.querySelectorAll('[data-chart]').length;
  var drawn = document.querySelectorAll('[data-chart][data-rendered] svg').length;
  if (all > 0 && drawn === all) done([performance.now(), all]); else requestAnimationFrame(check);
})();
"""


def measure_browser(app: FastAPI, loads: int) -> dict:
    """Page load to every chart drawn, in headless chromium, from the app under uvicorn."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium, driver_bin = shutil.which("chromium"), shutil.which("chromedriver")
    if not (chromium and driver_bin):
        raise SystemExit("--browser needs Debian's chromium and chromedriver (`make system-deps`)")
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.05)
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1400,1000",
    ):
        opts.add_argument(flag)
    d = webdriver.Chrome(service=Service(driver_bin), options=opts)
    d.set_script_timeout(60)
    url = f"http://127.0.0.1:{sock.getsockname()[1]}/dashboard"
    times, charts = [], 0
    try:
        for i in range(loads + 1):
            d.get(url)
            ms, charts = d.execute_async_script(ALL_DRAWN)
            if i:  # the first load warms the caches
                times.append(float(ms))
    finally:
        d.quit()
        server.should_exit = True
        thread.join(10)
        sock.close()
    times.sort()
    return {
        "endpoint": f"browser: /dashboard to {charts} charts drawn",
        "calls": loads,
        "median_ms": statistics.median(times),
        "p95_ms": times[min(int(0.95 * loads), loads - 1)],
        "max_ms": times[-1],
        "bytes": 0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--database-url", default=None, help="an empty, migrated database (default: temp SQLite)")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--browser", type=int, default=0, help="also time N page loads in headless chromium")
    args = ap.parse_args()
    torch.set_num_threads(1)

    tmp = tempfile.TemporaryDirectory()
    url = args.database_url or f"sqlite:///{tmp.name}/registry.db"
    upgrade(url)
    reg = Registry.from_url(url)
    t0 = time.perf_counter()
    build(reg, args.layers)
    build_s = time.perf_counter() - t0
    trace_eval = reg.task_detail(f"t{N_TASKS - 1}")["evaluations"][0]["id"]
    reg.dispose()

    rows = []
    settings = Settings(data_dir=Path(tmp.name) / "data", database_url=url)
    with TestClient(create_app(settings)) as client:
        experts = client.get("/dashboard/api/overview").json()["experts_per_layer"]
        assert experts == [64] * args.layers, experts
        for path in endpoints(args.layers, trace_eval):
            rows.append(measure(client, path, args.calls))
            print(f"{path}: {rows[-1]['median_ms']:.1f} ms", file=sys.stderr)
    if args.browser:
        rows.append(measure_browser(create_app(settings), args.browser))
        print(f"{rows[-1]['endpoint']}: {rows[-1]['median_ms']:.1f} ms", file=sys.stderr)

    print(
        f"\n{N_TASKS} tasks, {experts[0]} experts per layer, {args.layers} layers; {args.calls} calls each\n"
    )
    print("| endpoint | median (ms) | p95 (ms) | max (ms) | response (kB) |")
    print("|---|---|---|---|---|")
    for r in rows:
        size = f"{r['bytes'] / 1024:.1f}" if r["bytes"] else "–"
        print(
            f"| `{r['endpoint']}` | {r['median_ms']:.1f} | {r['p95_ms']:.1f} | {r['max_ms']:.1f} | {size} |"
        )
    api = [r for r in rows if "/api/" in r["endpoint"]]
    print(f"\nslowest data endpoint p95: {max(r['p95_ms'] for r in api):.1f} ms (goal < 100 ms)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "database": url.split(":", 1)[0] if args.database_url else "sqlite (temp file)",
        "tasks": N_TASKS,
        "experts_per_layer": experts[0],
        "layers": args.layers,
        "trace_calls": TRACE_CALLS,
        "calls": args.calls,
        "browser_loads": args.browser,
        "build_s": build_s,
    }
    args.out.write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")
    tmp.cleanup()


if __name__ == "__main__":
    main()
