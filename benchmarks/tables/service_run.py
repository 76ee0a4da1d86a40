"""Run stages as real jobs through the service: `sdp serve` (API + embedded worker) in a subprocess."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from sdp.client import Client


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Service:
    """`sdp serve` on 127.0.0.1 with its own data dir (its registry survives restarts: resumable)."""

    def __init__(self, data_dir: Path, env: dict[str, str] | None = None):
        self.data_dir, self.env = data_dir, env or {}
        self.proc: subprocess.Popen | None = None
        self.client: Client | None = None

    def __enter__(self) -> Client:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        port = free_port()
        env = {**os.environ, **self.env, "SDP_DATA_DIR": str(self.data_dir)}
        log = open(self.data_dir / "harness-serve.out", "ab")  # noqa: SIM115 - closed with the process
        sdp_cli = str(Path(sys.executable).with_name("sdp"))
        cmd = [sdp_cli, "serve", "--port", str(port), "--data-dir", str(self.data_dir)]
        self.proc = subprocess.Popen(
            cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        self.client = Client(f"http://127.0.0.1:{port}", timeout=120)
        deadline = time.monotonic() + 120
        while True:
            try:
                self.client.health()
                return self.client
            except Exception:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(
                        f"sdp serve did not start; see {self.data_dir / 'serve.log'}"
                    ) from None
                time.sleep(0.5)

    def __exit__(self, *exc: object) -> None:
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)


def wait_job(client: Client, job: dict[str, Any], label: str) -> dict[str, Any]:
    last = [0.0]

    def show(j: dict[str, Any]) -> None:
        p = j.get("progress") or {}
        if time.monotonic() - last[0] > 30:
            last[0] = time.monotonic()
            print(
                f"    {label}: {j.get('status')} step {p.get('step')}/{p.get('total_steps')} loss {p.get('loss')}"
            )

    done = client.job(job["job_id"], wait=True, progress=show, poll=2.0)
    if done["status"] != "succeeded":
        raise RuntimeError(f"{label}: job {done['id']} {done['status']}: {done.get('error')}")
    return done


def learn(
    client: Client, task: str, dataset: Path, mode: str, steps: int, curve: dict[str, Any] | None = None
) -> dict[str, Any]:
    """A learn job, followed to its end; with `curve` ({"every", "episodes", "max_steps"}) it records
    the stage's success curve (eval_every)."""
    kw = {}
    if curve:
        kw = {
            "eval_every": curve["every"],
            "eval_episodes": curve["episodes"],
            "eval_max_steps": curve["max_steps"],
            "eval_seed": curve["seed"],
        }
    job = wait_job(client, client.learn(task, dataset, mode=mode, steps=steps, **kw), f"learn {task}")
    info = client.task(task)
    res = job.get("result") or {}
    return {
        "job": job["id"],
        "mode": mode,
        "steps": steps,
        "version": info["version"],
        "params": {t["name"]: client.task(t["name"])["params"] for t in client.tasks()},
        "train": {k: res[k] for k in ("wall_s", "samples_per_s", "final_loss", "val_loss") if k in res},
        "curve": res.get("curve") or [],
    }


def evaluate(client: Client, task: str, episodes: int, seed: int, max_steps: int | None) -> dict[str, Any]:
    job = wait_job(
        client, client.evaluate(task, episodes=episodes, seed=seed, max_steps=max_steps), f"eval {task}"
    )
    r = job["result"]
    out = {
        k: r[k]
        for k in ("task", "success_rate", "ci95", "n_episodes", "successes", "mean_steps", "seed")
        if k in r
    }
    out["version"] = client.task(task)["version"]
    out["episode_success"] = [bool(e["success"]) for e in r.get("episodes", [])]
    return out
