"""The end-to-end demo (`make demo`): continual learning and router-only transfer, through the service.

1. Scripted demonstrations for lift, can and bread (`sdp demos generate`; skipped when the file is
   already there).
2. `sdp serve` in the background, its logs and PID in the data dir (reused if already running).
3. lift (base stage), then can (continual: new experts, old tasks frozen), then bread (transfer:
   only a new router, obs encoder, small adapters and a rank-2 update of the trunk's attention of
   its own, 1.95% of the parameters, over the existing experts; bread is can's
   sibling, the kind of target the library covers: stack needs a placing skill it lacks, see
   docs/transfer_study.md). After each stage every task learned so far is
   evaluated in simulation, which fills the continual success matrix.
4. The matrix and the parameter table (total, active, trainable per task), then the dashboard URL.

The server is left running: `python scripts/demo.py --stop` stops it. A rerun resumes where the
last one stopped (`demo-state.json` in the data dir records finished jobs). `--quick` is a smoke test
with a tiny model, a few demos and steps; it takes a few minutes on a laptop CPU.

    python scripts/demo.py                     # the full demo, 45+ min on a 2-core CPU
    python scripts/demo.py --quick --data-dir /tmp/sdp-quick
    python scripts/demo.py --stop
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
from click.exceptions import Exit
from rich.text import Text

from sdp.client import Client, ClientError
from service.cli.remote import check_finished, console, follow_job

# (task, learn mode): lift on an empty registry is a base stage
STAGES = [("lift", "auto"), ("can", "continual"), ("bread", "transfer")]
STAGE_KIND = {"auto": "base", "continual": "continual", "transfer": "transfer"}
# Measured on clean clones (2-core AMD EPYC, 2026-12-18, session 9), lift 1000 / can 1500 / bread
# 1000, 20 episodes each on new placements (seed 100000): on a quiet host, 22 min in all (.venv
# and demos included; training at 1,188-1,289 samples/s): lift 100%, can 65%, bread (transfer)
# 70%; an earlier run with other work beside it (30 min): lift 100%, can 90%, bread 90%. Session
# 8, same host: lift 100%, can 95%, bread 75%. The runs share demos and seeds, yet their training
# differed from the first stage on (in one process a seed trains the same weights bit for bit; the
# cause across processes is not found), and can's stage at 1500 steps spans 65-95%. Session 7
# (2-core Xeon, 2000 steps each): lift 100%, can 85%, bread 80%.
# At lr 3e-3 lift reaches 90-100% by step 500, and can 40-90% by step 750.
# With lift at 1000 steps at lr 1e-3 (session 5) can reached only 40% and bread 35%: the lift trunk is
# frozen for every later stage, so it must be trained well. `--steps N` sets every stage.
# Every stage records its success curve at 3 points (step 0, half-way, the end; `curve_episodes` each).
FULL = {
    "demos": 100,
    "steps": {"lift": 1000, "can": 1500, "bread": 1000},
    "episodes": 20,
    "max_steps": None,
    "curve_episodes": 10,
}
# Evaluations and curves place episode i at episode_seed(EVAL_SEED, i): placements the demos (seed 0,
# `sdp demos generate`'s default) never had. Before session 6 they used seed 0, i.e. the first demos'
# own placements.
EVAL_SEED = 100_000
QUICK = {"demos": 6, "steps": 20, "episodes": 2, "max_steps": 40, "curve_episodes": 1}
QUICK_ENV = {
    "SDP_MODEL_CONFIG": json.dumps(
        {"n_layer": 2, "n_emb": 64, "n_head": 4, "expert_hidden": 64, "n_experts": 4, "n_new_experts": 2}
    ),
    "SDP_TRAIN_CONFIG": json.dumps({"batch_size": 32, "warmup_steps": 2, "progress_every": 5}),
}


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description="End-to-end demo: demos, sdp serve, lift (base) -> can (continual) -> bread "
        "(router-only transfer), with an evaluation after each stage.",
        epilog="Stop the server it leaves running with: python scripts/demo.py --stop",
    )
    p.add_argument(
        "--data-dir", type=Path, default=Path(os.environ.get("SDP_DATA_DIR", "sdp-data")), help="Data dir "
        "of the server, demos, logs and demo state (default: $SDP_DATA_DIR, else ./sdp-data).",
    )  # fmt: skip
    p.add_argument("--port", type=int, default=8000, help="Port of the server (default: 8000).")
    p.add_argument(
        "--quick", action="store_true", help="Smoke test: tiny model, 6 demos, 20 steps, 2 episodes."
    )
    p.add_argument("--stop", action="store_true", help="Stop the server a previous run left running.")
    p.add_argument("--demos", type=int, help="Demonstration episodes per task (default: 100; quick: 6).")
    p.add_argument(
        "--steps",
        type=int,
        help="Training steps of every stage (default: lift 1000, can 1500, bread 1000; quick: 20).",
    )
    p.add_argument("--episodes", type=int, help="Evaluation episodes per task (default: 20; quick: 2).")
    return p.parse_args()


# -- the server ----------------------------------------------------------------------------------


def sdp_argv() -> list[str]:
    exe = Path(sys.executable).with_name("sdp")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "from service.cli import main; main()"]


def read_pid(data_dir: Path) -> int | None:
    try:
        pid = int((data_dir / "serve.pid").read_text().strip())
        os.kill(pid, 0)
        return pid
    except (OSError, ValueError):
        return None


def healthy(url: str) -> bool:
    try:
        return httpx.get(f"{url}/healthz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def start_server(data_dir: Path, port: int, quick: bool) -> str:
    url = f"http://127.0.0.1:{port}"
    pid = read_pid(data_dir)
    if pid and healthy(url):
        console.print(f"server already running (pid {pid}) at {url}")
        return url
    if healthy(url):
        raise SystemExit(f"error: another service answers at {url}; pick a free --port")
    env = dict(os.environ, **(QUICK_ENV if quick else {}))
    out = (data_dir / "serve.stdout").open("ab")
    proc = subprocess.Popen(
        [*sdp_argv(), "serve", "--data-dir", str(data_dir), "--port", str(port)],
        env=env,
        stdout=out,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,  # keeps running after this script, immune to its Ctrl-C
    )
    (data_dir / "serve.pid").write_text(f"{proc.pid}\n")
    with console.status(f"starting sdp serve at {url} (log {data_dir / 'serve.log'})"):
        deadline = time.monotonic() + 300
        while not healthy(url):
            if proc.poll() is not None or time.monotonic() > deadline:
                tail = (data_dir / "serve.stdout").read_text()[-2000:]
                raise SystemExit(f"error: sdp serve did not start; see {data_dir}/serve.log\n{tail}")
            time.sleep(0.5)
    console.print(f"sdp serve running (pid {proc.pid}) at {url}; logs in {data_dir}")
    return url


def worker_pid(data_dir: Path) -> int | None:
    """The embedded worker's pid, from the line `sdp serve` prints when it starts it."""
    try:
        lines = (data_dir / "serve.stdout").read_text().splitlines()
    except OSError:
        return None
    pids = [ln.split("worker pid ", 1)[1].split(",")[0] for ln in lines if "worker pid " in ln]
    return int(pids[-1]) if pids and pids[-1].isdigit() else None


def stop_server(data_dir: Path) -> int:
    pid = read_pid(data_dir)
    if pid is None:
        console.print(f"no demo server running for {data_dir}")
        (data_dir / "serve.pid").unlink(missing_ok=True)
        return 0
    os.kill(pid, signal.SIGTERM)  # sdp serve stops uvicorn, then its worker
    with console.status(f"stopping sdp serve (pid {pid})"):
        for _ in range(60):
            if read_pid(data_dir) is None:
                break
            time.sleep(0.5)
        else:  # it did not stop in 30 s: kill it, and the worker it started (its own group)
            for victim in (pid, worker_pid(data_dir)):
                if victim:
                    with contextlib.suppress(OSError):
                        os.killpg(victim, signal.SIGKILL)
    (data_dir / "serve.pid").unlink(missing_ok=True)
    console.print(f"stopped sdp serve (pid {pid})")
    return 0


# -- the stages ----------------------------------------------------------------------------------


class State:
    """demo-state.json: what finished, so that a rerun resumes instead of starting over."""

    def __init__(self, path: Path, config: dict[str, Any]):
        self.path = path
        self.data: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
        old = self.data.get("config")
        if old is not None and old != config:
            raise SystemExit(
                f"error: {path.parent} holds a demo run with other settings ({old}); "
                "use another --data-dir, or remove that one"
            )
        self.data["config"] = config
        self.data.setdefault("stages", {})
        self.save()

    def stage(self, task: str) -> dict[str, Any]:
        return self.data["stages"].setdefault(task, {"evals": {}})

    def save(self) -> None:
        self.path.write_text(json.dumps(self.data, indent=1))


DEMO_WORKERS = min(2, os.cpu_count() or 1)  # `sdp demos generate --workers`: the same file, sooner


def make_demos(data_dir: Path, task: str, episodes: int) -> Path:
    path = data_dir / "demos" / f"{task}-{episodes}.hdf5"
    if path.exists():
        console.print(f"demos for {task}: {path} exists, skipping generation")
        return path
    console.rule(f"[bold]scripted demonstrations: {task}")
    tmp = path.with_name(path.stem + ".part.hdf5")
    argv = [*sdp_argv(), "demos", "generate", "--task", task, "--episodes", str(episodes), "--out", str(tmp)]
    argv += ["--workers", str(DEMO_WORKERS)]
    if subprocess.run(argv).returncode != 0:
        raise SystemExit(f"error: demo generation for {task} failed")
    tmp.replace(path)
    return path


def learn(
    client: Client, state: State, task: str, mode: str, dataset: Path, steps: int, cfg: dict[str, Any]
) -> None:
    st = state.stage(task)
    if st.get("version") is not None:
        console.print(f"{task}: already learned (version {st['version']}), skipping")
        return
    console.rule(f"[bold]{task}: {STAGE_KIND[mode]} stage")
    if st.get("job") is None:
        job = client.learn(
            task,
            dataset,
            mode=mode,
            steps=steps,
            eval_every=max(1, steps // 2),
            eval_episodes=cfg["curve_episodes"],
            eval_max_steps=cfg["max_steps"],
            eval_seed=EVAL_SEED,
        )
        st["job"] = job["job_id"]
        state.save()
        console.print(f"queued job {job['job_id']} ({job.get('params', {}).get('mode', mode)})")
    final = follow_job(client, st["job"], task)
    if final.get("status") != "succeeded":
        st["job"] = None  # a rerun queues it again
        state.save()
    check_finished(final)
    result = final["result"]
    st.update(version=result["version"], stage=result["stage"], params=result.get("params"))
    state.save()
    curve = result.get("curve") or []
    if curve:
        pts = ", ".join(f"step {p['step']}: {100 * p['success_rate']:.0f}%" for p in curve)
        console.print(f"{task} success while it trained ({curve[0]['episodes']} episodes a point): {pts}")
    check = result.get("golden_check") or {}
    old = [f"{t['task']} v{t['version']}" for t in check.get("tasks", []) if not t.get("new")]
    if old:
        same = all(t.get("equal") for t in check["tasks"])
        console.print(f"older tasks {'unchanged, bit for bit' if same else 'CHANGED'}: {', '.join(old)}")


def evaluate(
    client: Client, state: State, after: str, task: str, episodes: int, max_steps: int | None
) -> None:
    evals = state.stage(after)["evals"]
    if "success_rate" in evals.get(task, {}):
        return
    if evals.get(task, {}).get("job") is None:
        job = client.evaluate(task, episodes=episodes, max_steps=max_steps, seed=EVAL_SEED)
        evals[task] = {"job": job["job_id"]}
        state.save()
    final = follow_job(client, evals[task]["job"], f"{task} eval")
    if final.get("status") != "succeeded":
        evals[task] = {}
        state.save()
    check_finished(final)
    r = final["result"]
    evals[task].update(success_rate=r["success_rate"], ci95=r.get("ci95"), n=r.get("n_episodes"))
    state.save()
    low, high = r.get("ci95") or (0.0, 1.0)
    console.print(
        f"{task} v{r.get('version')}: {100 * r['success_rate']:.0f}% of {r.get('n_episodes')} episodes "
        f"(95% interval {100 * low:.0f}-{100 * high:.0f}%)"
    )


def report(client: Client, state: State, url: str, data_dir: Path) -> None:
    from rich.table import Table

    tasks = [t for t, _ in STAGES]
    matrix = Table(title="Continual success matrix: success rate of each task after each stage")
    matrix.add_column("after stage")
    for t in tasks:
        matrix.add_column(t, justify="right")
    for i, (task, mode) in enumerate(STAGES):
        evals = state.stage(task)["evals"]
        cells = [
            f"{100 * evals[t]['success_rate']:.0f}%" if "success_rate" in evals.get(t, {}) else "-"
            for t in tasks[: i + 1]
        ]
        matrix.add_row(f"{i + 1}. {task} ({STAGE_KIND[mode]})", *cells, *[""] * (len(tasks) - i - 1))
    console.print(matrix)
    metrics_table(client.continual())
    params = Table(title="Parameters per task (active: used per token, trainable: trained by its stage)")
    for col in ("task", "stage", "version", "total", "active", "trainable"):
        params.add_column(col, justify="left" if col in ("task", "stage") else "right")
    for task in tasks:
        info = client.task(task)
        p = info["params"]
        stage = next((v["stage"] for v in info["versions"] if v["version"] == info["version"]), "-")
        params.add_row(
            task, stage, str(info["version"]), f"{p['total']:,}", f"{p['active']:,}", f"{p['trainable']:,}"
        )
    console.print(params)
    console.print(f"\ndashboard: [bold]{url}/dashboard[/bold]   API docs: {url}/docs")
    console.print(f"the server keeps running (pid file {data_dir / 'serve.pid'}); stop it with:")
    console.print(f"    python scripts/demo.py --stop --data-dir {data_dir}", markup=False)


def metrics_table(view: dict[str, Any]) -> None:
    """LIBERO's metrics under the matrix, as GET /continual computes them (docs/continual_metrics.md)."""
    from rich.table import Table

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.0f}%"

    m = view.get("metrics") or {"tasks": [], "means": {}}
    t = Table(
        title="Continual-learning metrics (LIBERO): FWT forward transfer, NBT forgetting (against the "
        "registered version; LIBERO's against the curve's best), AUC"
    )
    for col in ("task", "FWT", "NBT", "NBT (LIBERO)", "AUC"):
        t.add_column(col, justify="left" if col == "task" else "right")
    for r in m["tasks"]:
        t.add_row(r["task"], pct(r["fwt"]), pct(r["nbt"]), pct(r["nbt_libero"]), pct(r["auc"]))
    means = m.get("means") or {}
    t.add_row("mean", *(pct(means.get(k)) for k in ("fwt", "nbt", "nbt_libero", "auc")), style="bold")
    console.print(t)


def main() -> int:
    args = parse_args()
    data_dir = args.data_dir.resolve()
    if args.stop:
        return stop_server(data_dir)
    cfg = dict(QUICK if args.quick else FULL)
    cfg.update(
        {k: v for k, v in (("demos", args.demos), ("steps", args.steps), ("episodes", args.episodes)) if v}
    )
    data_dir.mkdir(parents=True, exist_ok=True)
    state = State(data_dir / "demo-state.json", {"quick": args.quick, **cfg})
    datasets = {task: make_demos(data_dir, task, cfg["demos"]) for task, _ in STAGES}
    url = start_server(data_dir, args.port, args.quick)
    try:
        with Client(url) as client:
            for i, (task, mode) in enumerate(STAGES):
                steps = cfg["steps"][task] if isinstance(cfg["steps"], dict) else cfg["steps"]
                learn(client, state, task, mode, datasets[task], steps, cfg)
                for old, _ in STAGES[: i + 1]:
                    evaluate(client, state, task, old, cfg["episodes"], cfg["max_steps"])
            report(client, state, url, data_dir)
    except (ClientError, Exit) as e:
        if isinstance(e, ClientError):  # follow_job and check_finished have printed theirs
            console.print(Text(f"error: {e}", style="red"))
        console.print(f"the server is still running, logs in {data_dir}: rerun to resume, or --stop")
        return int(getattr(e, "exit_code", 1) or 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
