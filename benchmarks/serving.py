"""Serving benchmark: `POST /policy/{task}/act` over real HTTP against uvicorn subprocesses.

    .venv/bin/python benchmarks/serving.py [--requests 60] [--clients 16] [--tasks 16] [--repeats 3]

The ratios below, all measured in this one run (the machine is shared and noisy, so the conditions are
interleaved round by round and each ratio uses the median over rounds):

- overhead: /act p50 at batch 1 / in-process `predict_action` p50 (goal <= 1.3)
- throughput: requests/s with `--clients` concurrent clients / requests/s one at a time (goal >= 2.5)
- isolation: /act p50 of the first task with `--tasks` tasks registered (and all of them cached) /
  with only that task registered (goal <= 1.05)
- pool (P1 of issue 17): /act p50 of the newest task of the `--tasks`-task registry, whose routers
  see the whole pool (8 + 4 (N-1) experts per layer), / that of its first task, whose routers see 8
  (goal <= 1.05)

/act is driven by a lean HTTP/1.1 client (benchmarks/loadgen.py: keep-alive connections, bodies
encoded before the clock starts, as wrk does), whose own CPU per request is recorded: on a 2-core
host the load generator shares the server's cores, and 16 httpx threads cost 4.3-4.8 core-ms per
request there (session 11), which the throughput ratio then charged to the server. The p50 of a
Python caller on httpx is recorded too (`http_p50_httpx_s`).

Two servers run side by side on 127.0.0.1: one on a registry holding only task t0, one on a registry
where t1..t{N-1} were added as continual stages (the expert pool grows by 4 per layer each time).
Policies are the default ModelConfig, trained for 2 steps. Latency depends on the weights only
through the routing: how many distinct experts a chunk touches, recorded for the first and the
newest task (`routing`). Routers trained longer touch fewer: with 300 steps a task on synthetic
data (MI loss on), the newest of 16 tasks touched 7.2 distinct experts per DDIM step and layer
against 10.8 at 2 steps (the first task: 5.5 and 5.3), and its in-process chunk was 1.38x the first
task's against 1.35x (one run each, session 16, with training beside it).
Prints a Markdown table and writes benchmarks/results/serving.json. `--expert-dtype float16` runs the
servers and the in-process baseline with float16 expert weights (SDP_EXPERT_DTYPE, sdp.kernels) and
writes serving_float16.json instead.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import torch  # noqa: E402

from benchmarks import loadgen  # noqa: E402
from sdp import kernels  # noqa: E402
from sdp.artifacts import export_stage  # noqa: E402
from sdp.config import ModelConfig, TaskSpec, TrainConfig  # noqa: E402
from sdp.data.dataset import WindowDataset  # noqa: E402
from sdp.data.synthetic import OBS_DIMS, synthetic_demos  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.moe import RoutingRecord  # noqa: E402
from sdp.normalizer import Normalizer  # noqa: E402
from sdp.stages import Stage, add_task  # noqa: E402
from sdp.train import train  # noqa: E402
from sdp.usage import compute_usage  # noqa: E402
from service.db import upgrade  # noqa: E402
from service.registry import Registry  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "serving.json"
TRAIN = TrainConfig(steps=2, batch_size=16, warmup_steps=1, progress_every=1, bf16=False)


def build(reg: Registry, job: str, task: str, kind: int) -> Any:
    """A stage trained for 2 steps on synthetic demos, as a worker would build it."""
    policy, lib = reg.build_policy_for_stage(task, "auto", ModelConfig())
    spec = TaskSpec(task, dict(OBS_DIMS))
    ds = WindowDataset(synthetic_demos(kind, 4, 30).episodes, spec, policy.cfg)
    norm = Normalizer.fit(*ds.frames())
    n_new = {"base": policy.cfg.n_experts, "continual": policy.cfg.n_new_experts}[lib.mode]
    ids = reg.allocate_expert_ids(job, n_new)
    add_task(policy, spec, Stage(lib.mode), {task: norm}, new_expert_ids=ids, seed=kind)
    train(policy, {task: ds}, TRAIN)
    compute_usage(policy, task, ds, n_windows=64)
    return export_stage(policy, lib.mode, [task], ids), lib.parent_trunk


def distinct_experts(reg: Registry, task: str) -> dict[str, Any]:
    """How many experts one batch-1 chunk of `task` touches in each layer: per DDIM step (the
    weights a step streams) and over the whole chunk (what must stay in cache between steps). A
    router that sees a larger pool spreads its tokens over more of it: P1's cost."""
    policy, _ = reg.task_policy(task)
    obs = obs_tensors(obs_body(0))
    rec = RoutingRecord()
    policy.predict_action(obs, task, generator=torch.Generator().manual_seed(0), record=rec)
    layers = len(policy.moe_layers)
    return {
        "candidates": len(policy.moe_layers[0].routers[task].candidates),
        "per_step_mean": statistics.mean(len(c.unique()) for c in rec.choices),
        "per_chunk_by_layer": [len(torch.cat(rec.choices[i::layers]).unique()) for i in range(layers)],
    }


def machine() -> dict[str, Any]:
    """The host a serving benchmark ran on, for its JSON."""
    return {
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "kernels": kernels.kernel_name(),
        "load_avg_1m": os.getloadavg()[0],
    }


def write_result(result: dict[str, Any], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out.relative_to(ROOT)}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(url: str, data_dir: Path, threads: int) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "SDP_DATABASE_URL": url,
        "SDP_DATA_DIR": str(data_dir),
        "SDP_TORCH_THREADS": str(threads),
        "SDP_POLICY_CACHE_SIZE": "32",
    }
    cmd = [sys.executable, "-m", "uvicorn", "--factory", "service.app:create_app", "--host", "127.0.0.1"]
    cmd += ["--port", str(port), "--log-level", "warning", "--no-access-log"]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError(f"server on {base} did not start")


def obs_tensors(body: dict[str, Any]) -> dict[str, torch.Tensor]:
    """An /act body's observations as predict_action takes them, batch 1."""
    return {k: torch.tensor(v)[None] for k, v in body["obs"].items()}


def obs_body(i: int) -> dict[str, Any]:
    g = torch.Generator().manual_seed(i)
    return {"obs": {k: torch.rand(2, d, generator=g).tolist() for k, d in OBS_DIMS.items()}, "seed": i}


def latencies(
    client: httpx.Client, policy: Any, targets: dict[str, tuple[str, str]], n: int
) -> dict[str, float]:
    """p50 of in-process predict and of /act on each (server, task), the samples interleaved one by
    one so that load from other tenants of the machine hits every condition alike. /act is timed
    with the lean client (benchmarks/loadgen.py, bodies encoded before the clock starts) and, on the
    first target, with httpx as well (`<name>_httpx`: what a Python caller using httpx sees)."""
    conns = {name: loadgen.Conn(base) for name, (base, _) in targets.items()}
    first = next(iter(targets))
    times: dict[str, list[float]] = {"inproc": [], **{k: [] for k in targets}, f"{first}_httpx": []}
    try:
        for i in range(n):
            body = obs_body(i)
            obs = obs_tensors(body)
            reqs = {k: loadgen.encode_post(b, f"/policy/{t}/act", body) for k, (b, t) in targets.items()}
            t0 = time.perf_counter()
            policy.predict_action(obs, "t0", generator=torch.Generator().manual_seed(i))
            times["inproc"].append(time.perf_counter() - t0)
            for name, conn in conns.items():
                t0 = time.perf_counter()
                conn.post(reqs[name])
                times[name].append(time.perf_counter() - t0)
            base, task = targets[first]
            t0 = time.perf_counter()
            r = client.post(f"{base}/policy/{task}/act", json=body)
            times[f"{first}_httpx"].append(time.perf_counter() - t0)
            r.raise_for_status()
    finally:
        for conn in conns.values():
            conn.close()
    return {k: statistics.median(v) for k, v in times.items()}


def throughput(base: str, task: str, n: int, clients: int) -> loadgen.Run:
    """n requests over `clients` keep-alive connections, each sending its share back to back
    (1: one at a time), from the lean load generator (bodies encoded before the clock starts)."""
    per = n // clients
    if per == 0:
        raise ValueError(f"{n} requests cannot be spread over {clients} clients")
    bodies = [loadgen.encode_post(base, f"/policy/{task}/act", obs_body(i)) for i in range(per * clients)]
    return loadgen.run(base, [bodies[k * per : (k + 1) * per] for k in range(clients)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--requests", type=int, default=40, help="latency samples per condition and round")
    ap.add_argument(
        "--throughput-requests", type=int, default=192, help="requests per throughput measurement"
    )
    ap.add_argument("--clients", type=int, default=16, help="concurrent clients for the throughput ratio")
    ap.add_argument("--tasks", type=int, default=16, help="tasks in the larger registry")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved rounds")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (server and in-process)")
    ap.add_argument(
        "--expert-dtype",
        choices=("float32", "float16"),
        default="float32",
        help="expert weights of the native kernels, servers and in-process alike (SDP_EXPERT_DTYPE)",
    )
    args = ap.parse_args()
    kernels.set_expert_dtype(args.expert_dtype)  # in-process, and the servers inherit it
    out = OUT if args.expert_dtype == "float32" else OUT.with_name(f"serving_{args.expert_dtype}.json")
    torch.set_num_threads(args.threads)

    tmp = Path(tempfile.mkdtemp(prefix="sdp-bench-serving-"))
    url1, url_n = f"sqlite:///{tmp / 'one.db'}", f"sqlite:///{tmp / 'many.db'}"
    for url in (url1, url_n):
        upgrade(url)
    reg1, reg_n = Registry.from_url(url1), Registry.from_url(url_n)
    train_s = register_s = 0.0
    for i in range(args.tasks):
        t0 = time.perf_counter()
        outputs, parent = build(reg_n, f"job-t{i}", f"t{i}", i)
        t1 = time.perf_counter()
        for reg in (reg1, reg_n) if i == 0 else (reg_n,):
            reg.register_stage(f"job-t{i}", outputs, {}, parent)
        train_s, register_s = train_s + t1 - t0, register_s + time.perf_counter() - t1
    pool = len(reg_n.list_experts(layer=0))
    routing = {t: distinct_experts(reg_n, t) for t in ("t0", f"t{args.tasks - 1}")}
    print(
        f"registries: 1 task / {args.tasks} tasks, {pool} experts per layer "
        f"(stages built in {train_s:.1f} s, registered with golden checks in {register_s:.1f} s)"
    )

    servers = [start_server(url1, tmp / "d1", args.threads), start_server(url_n, tmp / "dn", args.threads)]
    (_, base1), (_, base_n) = servers
    rounds: list[dict[str, float]] = []
    try:
        with httpx.Client(timeout=60) as c:
            for i in range(args.tasks):  # every task of the large registry assembled and cached
                c.post(f"{base_n}/policy/t{i}/act", json=obs_body(0)).raise_for_status()
            for _ in range(10):
                c.post(f"{base1}/policy/t0/act", json=obs_body(0)).raise_for_status()
                c.post(f"{base_n}/policy/t0/act", json=obs_body(0)).raise_for_status()
            policy, _ = reg1.task_policy("t0")
            newest = f"t{args.tasks - 1}"
            targets = {"one": (base1, "t0"), "many": (base_n, "t0"), "newest": (base_n, newest)}
            latencies(c, policy, targets, 5)
            for r in range(args.repeats):
                lat = latencies(c, policy, targets, args.requests)
                serial = throughput(base1, "t0", args.throughput_requests, 1)
                concurrent = throughput(base1, "t0", args.throughput_requests, args.clients)
                row = {
                    "inproc_p50_s": lat["inproc"],
                    "http_p50_s": lat["one"],
                    "http_p50_httpx_s": lat["one_httpx"],
                    "http_p50_many_tasks_s": lat["many"],
                    "http_p50_newest_task_s": lat["newest"],
                    "serial_rps": serial.rps,
                    "concurrent_rps": concurrent.rps,
                    "serial_client_core_ms": serial.client_core_ms,
                    "concurrent_client_core_ms": concurrent.client_core_ms,
                }
                rounds.append(row)
                print(f"round {r + 1}: " + ", ".join(f"{k}={v:.4g}" for k, v in row.items()))
            metrics = c.get(f"{base1}/metrics").text
    finally:
        for proc, _ in servers:
            proc.terminate()
            proc.wait(timeout=30)
        reg1.dispose()
        reg_n.dispose()

    med = {k: statistics.median(r[k] for r in rounds) for k in rounds[0]}
    ratios = {
        "http_over_inproc_p50": med["http_p50_s"] / med["inproc_p50_s"],
        "concurrent_over_serial_throughput": med["concurrent_rps"] / med["serial_rps"],
        "many_tasks_over_one_task_p50": med["http_p50_many_tasks_s"] / med["http_p50_s"],
        "newest_over_first_task_p50": med["http_p50_newest_task_s"] / med["http_p50_many_tasks_s"],
        "httpx_over_inproc_p50": med["http_p50_httpx_s"] / med["inproc_p50_s"],  # no goal: the caller's cost
    }
    goals = {
        "http_over_inproc_p50": ("<=", 1.3),
        "concurrent_over_serial_throughput": (">=", 2.5),
        "many_tasks_over_one_task_p50": ("<=", 1.05),
        "newest_over_first_task_p50": ("<=", 1.05),
    }
    batch_counts = [line for line in metrics.splitlines() if line.startswith("sdp_batch_size_bucket")]
    rows = [
        (
            "/act p50 / in-process predict p50 (batch 1)",
            "http_over_inproc_p50",
            f"{med['http_p50_s'] * 1e3:.2f} ms / {med['inproc_p50_s'] * 1e3:.2f} ms",
        ),
        (
            f"throughput, {args.clients} clients / serial",
            "concurrent_over_serial_throughput",
            f"{med['concurrent_rps']:.1f} / {med['serial_rps']:.1f} req/s",
        ),
        (
            f"/act p50, {args.tasks} tasks / 1 task",
            "many_tasks_over_one_task_p50",
            f"{med['http_p50_many_tasks_s'] * 1e3:.2f} ms / {med['http_p50_s'] * 1e3:.2f} ms",
        ),
        (
            f"/act p50, newest task ({pool} experts per layer) / first task (8), {args.tasks} tasks",
            "newest_over_first_task_p50",
            f"{med['http_p50_newest_task_s'] * 1e3:.2f} ms / {med['http_p50_many_tasks_s'] * 1e3:.2f} ms",
        ),
    ]
    print("\n| measure | ratio | goal | values (median of rounds) |\n|---|---|---|---|")
    for label, key, values in rows:
        op, goal = goals[key]
        ok = ratios[key] <= goal if op == "<=" else ratios[key] >= goal
        print(f"| {label} | {ratios[key]:.3f} {'ok' if ok else 'MISSED'} | {op} {goal} | {values} |")
    for t, r in routing.items():
        print(
            f"{t}: {r['candidates']} candidate experts per layer; a batch-1 chunk touches "
            f"{r['per_step_mean']:.1f} distinct experts per DDIM step and layer, {r['per_chunk_by_layer']} "
            "over the chunk, by layer"
        )
    print(
        f"\nthe same /act from httpx: p50 {med['http_p50_httpx_s'] * 1e3:.2f} ms "
        f"({med['http_p50_httpx_s'] / med['inproc_p50_s']:.3f}x in-process); the load generator's own CPU: "
        f"{med['serial_client_core_ms']:.3f} core-ms a request serially, "
        f"{med['concurrent_client_core_ms']:.3f} with {args.clients} clients"
    )
    result = {
        "ratios": ratios,
        "goals": {k: f"{op} {g}" for k, (op, g) in goals.items()},
        "medians": med,
        "rounds": rounds,
        "config": {**vars(args), "model": "ModelConfig() defaults", "experts_per_layer": pool},
        "batch_size_buckets": batch_counts,
        "routing": routing,
        "machine": machine(),
    }
    write_result(result, out)


if __name__ == "__main__":
    main()
