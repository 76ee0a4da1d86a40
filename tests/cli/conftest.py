"""CLI and client tests run against real services on 127.0.0.1:

- `served`: the real `sdp serve` command in a subprocess (uvicorn, SQLite registry and the server-less
  broker in a tmp data dir, and its embedded Celery worker), with a tiny model so a stage trains in
  seconds. Once per session.
- `learned`: `sdp learn lift` run through the CLI against `served`, on 2 scripted lift demos made
  with `sdp demos generate`. Tests that need a served task use it.
- `token_url`: the app factory under uvicorn in a thread with SDP_API_TOKENS set and no worker, for
  the 401/403 paths.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from click.testing import Result
from typer.testing import CliRunner

from service.cli import _register, app

TOKEN = "s3cret-token"
TINY_MODEL = {"n_layer": 2, "n_emb": 64, "n_head": 4, "expert_hidden": 64, "n_experts": 4, "n_new_experts": 2}
TINY_TRAIN = {"batch_size": 32, "warmup_steps": 2, "progress_every": 2, "ema_decay": 0.0}
START_TIMEOUT_S = 180.0

_register()


def run_cli(*args: str, env: dict[str, str | None] | None = None) -> Result:
    """Invoke `sdp ARGS` in this process (typer's CliRunner); stdout and stderr stay separate.
    `env` entries set (or, with None, remove) environment variables for the call."""
    return CliRunner().invoke(app, list(args), env=env, catch_exceptions=False)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_healthy(url: str, timeout: float, alive: Callable[[], bool] = lambda: True) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not alive():
            raise RuntimeError(f"the service at {url} exited before it answered")
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise TimeoutError(f"the service at {url} did not answer /healthz in {timeout} s")


@dataclass(frozen=True)
class Served:
    url: str
    data_dir: Path
    proc: subprocess.Popen[bytes]


@pytest.fixture(scope="session")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    data_dir = tmp_path_factory.mktemp("served") / "data"
    port = free_port()
    env = dict(os.environ)
    for k in ("SDP_DATABASE_URL", "SDP_BROKER_URL", "SDP_API_TOKENS", "SDP_URL", "SDP_TOKEN"):
        env.pop(k, None)
    env.update(
        SDP_MODEL_CONFIG=json.dumps(TINY_MODEL),
        SDP_TRAIN_CONFIG=json.dumps(TINY_TRAIN),
        SDP_EVAL_WORKERS="1",
        SDP_TORCH_THREADS="1",
        SDP_PROGRESS_INTERVAL_S="0.2",
    )
    argv = [sys.executable, "-c", "from service.cli import main; main()", "serve"]
    argv += ["--data-dir", str(data_dir), "--port", str(port)]
    out = (data_dir.parent / "serve.stdout").open("wb")
    proc = subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, START_TIMEOUT_S, alive=lambda: proc.poll() is None)
        yield Served(url, data_dir, proc)
    except Exception:
        for name in ("serve.stdout", "data/serve.log", "data/worker.log"):
            path = data_dir.parent / name
            if path.exists():
                sys.stderr.write(f"--- {name}\n{path.read_text()[-4000:]}\n")
        raise
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        out.close()


@dataclass(frozen=True)
class Learned:
    result: Result  # of `sdp learn lift ...`
    dataset: Path


@pytest.fixture(scope="session")
def lift_hdf5(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("demos") / "lift.hdf5"
    res = run_cli("demos", "generate", "--task", "lift", "--episodes", "2", "--out", str(path))
    assert res.exit_code == 0, res.output
    return path


@pytest.fixture(scope="session")
def learned(served: Served, lift_hdf5: Path) -> Learned:
    res = run_cli("learn", "lift", "--dataset", str(lift_hdf5), "--steps", "6", "--url", served.url)
    assert res.exit_code == 0, res.output
    return Learned(res, lift_hdf5)


@contextlib.contextmanager
def app_in_thread(settings: Any) -> Iterator[str]:
    """The app factory under uvicorn in a thread, on a fresh migrated registry; yields its URL."""
    import uvicorn

    from service.app import create_app
    from service.db import upgrade

    settings.ensure_dirs()
    upgrade(settings.db_url)
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, 60, alive=thread.is_alive)
        yield url
    finally:
        server.should_exit = True
        thread.join(timeout=10)


@pytest.fixture(scope="session")
def token_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    from service.settings import Settings

    with app_in_thread(
        Settings(data_dir=tmp_path_factory.mktemp("token") / "data", api_tokens=[TOKEN])
    ) as url:
        yield url
