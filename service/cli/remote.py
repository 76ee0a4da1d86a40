"""What the client commands share: the --url/--token options, one-line errors, formatting, and
following a job in the terminal (a live rich progress bar fed by `Client.job(wait=True)`).
`scripts/demo.py` uses these too."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sys
import threading
from collections.abc import Iterator
from enum import Enum
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, ProgressColumn, Task, TextColumn, TimeElapsedColumn
from rich.text import Text

from sdp.client import APIError, Client, ClientError

console = Console(highlight=False, soft_wrap=True)
err_console = Console(stderr=True, highlight=False, soft_wrap=True)

PANEL = "Client commands (talk to a service over HTTP: --url or SDP_URL)"


class Mode(str, Enum):
    auto = "auto"
    continual = "continual"
    transfer = "transfer"


class Status(str, Enum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


Url = Annotated[
    str | None,
    typer.Option(
        "--url",
        envvar="SDP_URL",
        show_default=False,
        help="Base URL of the sdp service. Default: $SDP_URL, else http://127.0.0.1:8000.",
    ),
]
Token = Annotated[
    str | None,
    typer.Option(
        "--token",
        envvar="SDP_TOKEN",
        show_default=False,
        help="API token, sent as 'Authorization: Bearer <token>'; needed for changes when the service "
        "sets SDP_API_TOKENS. Default: $SDP_TOKEN, else none.",
    ),
]
AsJson = Annotated[bool, typer.Option("--json", help="Print the API's JSON answer instead of a table.")]
TaskArg = Annotated[str, typer.Argument(help="Task name, e.g. lift.", show_default=False)]


def print_json(data: Any) -> None:
    sys.stdout.write(json.dumps(data, indent=2, default=str) + "\n")


def fmt_int(n: Any) -> str:
    return f"{n:,}" if isinstance(n, int) else "-"


def params_line(params: dict[str, Any]) -> str:
    total, active, trainable = (params.get(k) for k in ("total", "active", "trainable"))
    share = (
        f" ({trainable / total:.2%} of total)"
        if isinstance(trainable, int) and isinstance(total, int) and total
        else ""
    )
    return (
        f"parameters: total {fmt_int(total)}, active {fmt_int(active)}, trainable {fmt_int(trainable)}{share}"
    )


def learn_summary(result: dict[str, Any]) -> list[str]:
    """A learn job's result in a few lines: the version, training, and the zero-forgetting check."""
    lines = [f"version {result.get('version')} ({result.get('stage')} stage)"]
    if result.get("final_loss") is not None:
        lines[0] += (
            f", final loss {result['final_loss']:.4f} after {result.get('steps')} steps "
            f"in {result.get('train_wall_s', 0):.1f} s"
        )
    if result.get("params"):
        lines.append(params_line(result["params"]))
    check = result.get("golden_check") or {}
    old = [t for t in check.get("tasks", []) if not t.get("new")]
    if old:
        same = all(t.get("equal") for t in old)
        names = ", ".join(f"{t['task']} v{t['version']}" for t in old)
        lines.append(f"older tasks {'unchanged, bit for bit' if same else 'CHANGED'}: {names}")
    return lines


def success_line(task: str, result: dict[str, Any], version: Any = None) -> str:
    from sdp.sim.stats import wilson_interval

    episodes = result.get("episodes") or []
    n = int(result.get("n_episodes") or len(episodes))
    if episodes and isinstance(episodes[0], dict):
        k = sum(bool(e.get("success")) for e in episodes)
    else:
        k = int(result.get("successes") or round(float(result.get("success_rate", 0.0)) * n))
    low, high = result.get("ci95") or wilson_interval(k, n)
    rate = float(result.get("success_rate", k / n if n else 0.0))
    name = f"{task} v{version}" if version is not None else task
    return (
        f"{name}: success rate {100 * rate:.1f}% ({k}/{n} episodes), "
        f"95% interval {100 * low:.1f}-{100 * high:.1f}%"
    )


# -- learn and evaluate ---------------------------------------------------------------------------


EXIT_ERROR = 1  # an API error, an unreachable service, a failed or cancelled job
EXIT_INTERRUPTED = 130  # Ctrl-C


def fail(message: str, code: int = EXIT_ERROR) -> typer.Exit:
    """Print `error: message` as one line on stderr; return the Exit to raise."""
    err_console.print(Text(f"error: {message}", style="red"), soft_wrap=True)
    return typer.Exit(code)


@contextlib.contextmanager
def api_errors() -> Iterator[None]:
    """Turn the client's errors (and a missing local file) into one line and a non-zero exit."""
    try:
        yield
    except ClientError as e:
        raise fail(str(e)) from None
    except FileNotFoundError as e:
        raise fail(str(e)) from None


def make_client(url: str | None, token: str | None) -> Client:
    return Client(url=url, token=token if token else os.environ.get("SDP_TOKEN"))


# -- progress -------------------------------------------------------------------------------------


def _fmt_duration(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "-:--:--"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class _EtaColumn(ProgressColumn):
    """The worker's own ETA when it reports one (it knows its throughput), else rich's estimate."""

    def render(self, task: Task) -> Text:
        eta = task.fields.get("eta_s")
        if eta is None:
            eta = task.time_remaining
        return Text(f"ETA {_fmt_duration(eta)}", style="cyan")


def _learn_fields(progress: dict[str, Any]) -> str:
    parts = []
    if progress.get("loss") is not None:
        parts.append(f"loss {progress['loss']:.4f}")
    if progress.get("samples_per_s"):
        parts.append(f"{progress['samples_per_s']:,.0f} samples/s")
    if progress.get("phase") == "evaluating" and progress.get("curve_step") is not None:
        done = progress.get("episodes_done") or 0
        parts.append(
            f"curve @ step {progress['curve_step']}: episode {done}/{progress.get('total_episodes', '?')}"
        )
    elif progress.get("curve"):  # the latest point of the success curve
        last = progress["curve"][-1]
        parts.append(f"success {last['success_rate']:.2f} @ step {last['step']}")
    return "  ".join(parts)


def _eval_fields(progress: dict[str, Any]) -> str:
    succ = progress.get("successes")
    done = progress.get("step") or progress.get("episodes_done")
    if succ is None or not done:
        return ""
    return f"{succ}/{done} succeeded"


@contextlib.contextmanager
def _deferred_ctrl_c() -> Iterator[threading.Event]:
    """Ctrl-C sets the yielded event instead of raising wherever the main thread happens to be.

    A KeyboardInterrupt raised in the middle of an HTTP request or of a progress-bar redraw can leave
    the connection pool or the bar's locks half-held, and the cancel request that follows then hangs.
    The follower checks the event between polls and stops there. A second Ctrl-C raises at once.
    Outside the main thread (no signal handlers there) the event is never set.
    """
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def on_sigint(signum: int, frame: Any) -> None:
        if flag.is_set():
            raise KeyboardInterrupt
        flag.set()

    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def follow_job(client: Client, job_id: str, label: str, poll: float = 0.5) -> dict[str, Any]:
    """Show the job's progress until it ends and return the final job dict.

    Ctrl-C stops following (at the next poll) and offers to cancel the job; it then exits with code
    130.
    """
    columns = (
        TextColumn("[bold]{task.description}[/bold]"),
        TextColumn("{task.fields[status]}", style="dim"),
        BarColumn(bar_width=24),
        TextColumn("{task.completed:.0f}/{task.fields[total_text]}"),
        TextColumn("{task.fields[extra]}"),
        _EtaColumn(),
        TimeElapsedColumn(),
    )
    info: dict[str, Any] = {"status": "queued"}
    try:
        with _deferred_ctrl_c() as interrupted, Progress(*columns, console=console, transient=False) as bar:
            row = bar.add_task(label, total=None, status="queued", total_text="?", extra="", eta_s=None)

            def update(job: dict[str, Any]) -> None:
                nonlocal info
                if interrupted.is_set():
                    raise KeyboardInterrupt
                info = job
                p = job.get("progress") or {}
                total = p.get("total_steps")
                step = p.get("step") or 0
                extra = _eval_fields(p) if job.get("kind") == "evaluate" else _learn_fields(p)
                if job.get("status") == "succeeded" and total:
                    step = total
                status = job.get("status", "")
                if status == "running" and p.get("phase"):
                    status = f"running: {p['phase']}"
                bar.update(
                    row,
                    total=total,
                    completed=step,
                    status=status,
                    total_text=str(total) if total else "?",
                    extra=extra,
                    eta_s=p.get("eta_s") if job.get("status") == "running" else None,
                )

            client.job(job_id, wait=True, progress=update, poll=poll)
    except KeyboardInterrupt:
        _offer_cancel(client, job_id)
        raise typer.Exit(EXIT_INTERRUPTED) from None
    return info


def _offer_cancel(client: Client, job_id: str) -> None:
    console.print()
    try:
        cancel = typer.confirm(f"Stopped following job {job_id}. Cancel the job?", default=False)
    except (KeyboardInterrupt, typer.Abort, EOFError):
        cancel = False
    if not cancel:
        console.print(f"job {job_id} keeps running; follow it again with: sdp job {job_id} --follow")
        return
    try:
        client.cancel(job_id)
    except ClientError as e:
        err_console.print(Text(f"error: could not cancel job {job_id}: {e}", style="red"), soft_wrap=True)
        return
    console.print(f"cancel requested: job {job_id} stops at its next step")


def one_line(text: str) -> str:
    """A job's error as one line: its first line, or a traceback's last (the exception itself)."""
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    if not lines:
        return ""
    return lines[-1] if lines[0].startswith("Traceback") else lines[0]


def check_finished(job: dict[str, Any]) -> None:
    """Exit non-zero, with one line, unless the job succeeded."""
    status = job.get("status")
    if status == "succeeded":
        return
    reason = one_line(job.get("error") or "no reason given")
    if status == "cancelled":
        raise fail(f"job {job.get('id')} was cancelled: {reason}")
    raise fail(f"job {job.get('id')} {status}: {reason}")


__all__ = [
    "APIError",
    "EXIT_ERROR",
    "EXIT_INTERRUPTED",
    "api_errors",
    "check_finished",
    "console",
    "err_console",
    "fail",
    "follow_job",
    "make_client",
    "one_line",
]
