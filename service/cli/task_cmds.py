"""Client commands for tasks and the policy: `sdp tasks`, `task`, `alias`, `export`, `act`.

They talk to a running service over HTTP (`sdp.client.Client`), like service/cli/client_cmds.py.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from service.cli import app
from service.cli.remote import (
    PANEL,
    AsJson,
    TaskArg,
    Token,
    Url,
    api_errors,
    console,
    fail,
    fmt_int,
    make_client,
    params_line,
    print_json,
)


@app.command("tasks", rich_help_panel=PANEL)
def tasks_cmd(as_json: AsJson = False, url: Url = None, token: Token = None) -> None:
    """List the registered tasks and the version each serves.

    Example:

        sdp tasks --url http://127.0.0.1:8000
    """
    with api_errors(), make_client(url, token) as client:
        tasks = client.tasks()
    if as_json:
        print_json(tasks)
        return
    if not tasks:
        console.print("no tasks yet: teach one with sdp learn TASK --dataset FILE.hdf5")
        return
    table = Table("task", "env", "version", "versions", "obs keys (dims)", "action dim")
    for t in tasks:
        dims = t.get("obs_keys") or {}
        keys = f"{len(dims)} ({sum(dims.values())})"
        table.add_row(
            t["name"], t.get("env") or "-", f"{t.get('version')}{' (pinned)' if t.get('pinned') else ''}",
            str(t.get("n_versions", "-")), keys,
            str(t.get("action_dim", "-")),
        )  # fmt: skip
    console.print(table)


@app.command("task", rich_help_panel=PANEL)
def task_cmd(task: TaskArg, as_json: AsJson = False, url: Url = None, token: Token = None) -> None:
    """Show one task: observation keys, To/Ta, versions, parameter counts, evaluations.

    Example:

        sdp task lift
    """
    with api_errors(), make_client(url, token) as client:
        t = client.task(task)
    if as_json:
        print_json(t)
        return
    keys = ", ".join(f"{k} ({d})" for k, d in (t.get("obs_keys") or {}).items())
    pinned = " (pinned: new versions do not move it)" if t.get("pinned") else ""
    env = t.get("env") or ("- (no simulator: not evaluable)" if t.get("evaluable") is False else "-")
    console.print(f"[bold]{t['name']}[/bold] env {env}, serves version {t['version']}{pinned}")
    console.print(f"obs keys: {keys}; To={t.get('n_obs_steps')}, Ta={t.get('n_action_steps')}", markup=False)
    names = t.get("action_names")
    console.print(
        f"actions: {t.get('action_dim')} per step" + (f" ({', '.join(names)})" if names else ""), markup=False
    )
    console.print(params_line(t.get("params") or {}))
    table = Table("version", "stage", "total", "active", "trainable", "created")
    for v in t.get("versions", []):
        p = v.get("params") or {}
        name = f"{v['version']}{' *' if v.get('current') else ''}"
        table.add_row(
            name, v.get("stage", "-"), fmt_int(p.get("total")), fmt_int(p.get("active")),
            fmt_int(p.get("trainable")), str(v.get("created_at", ""))[:19],
        )  # fmt: skip
    console.print(table)
    for e in t.get("evaluations", [])[:5]:
        low, high = e.get("ci95") or (0.0, 1.0)
        console.print(
            f"evaluation of v{e['version']}: {100 * e['success_rate']:.1f}% over {e['episodes']} episodes "
            f"(95% interval {100 * low:.1f}-{100 * high:.1f}%)"
        )


@app.command(rich_help_panel=PANEL)
def alias(
    task: TaskArg,
    version: Annotated[int, typer.Argument(help="The version the task should serve.", show_default=False)],
    pin: Annotated[
        bool,
        typer.Option(
            "--pin/--no-pin",
            help="--pin: stay on this version when new versions register. --no-pin (the default): "
            "the next version that registers moves the alias to it.",
        ),
    ] = False,
    url: Url = None,
    token: Token = None,
) -> None:
    """Point a task at one of its versions: roll back, or pin.

    Example:

        sdp alias lift 1 --pin
    """
    with api_errors(), make_client(url, token) as client:
        out = client.set_alias(task, version, pin=pin)
    how = "pinned: new versions will not move it" if out.get("pinned") else "the next version will move it"
    console.print(f"{task} now serves version {out.get('version')} (was {out.get('previous')}); {how}")


@app.command(rich_help_panel=PANEL)
def export(
    task: TaskArg,
    out: Annotated[
        Path,
        typer.Option(
            "--out", "-o", show_default=False, help="Bundle file to write (a zip, e.g. lift.sdp.zip)."
        ),
    ],
    version: Annotated[
        int | None,
        typer.Option(min=1, show_default=False, help="Version to export. Default: the served one."),
    ] = None,
    url: Url = None,
    token: Token = None,
) -> None:
    """Export a task's policy bundle, which runs offline with sdp.load_bundle(path).

    Example:

        sdp export lift --out lift.sdp.zip
    """
    with api_errors(), make_client(url, token) as client:
        path = client.export(task, out, version=version)
    console.print(f"wrote {task} bundle to {path} ({path.stat().st_size / 1024:,.0f} KiB)", soft_wrap=True)


@app.command(rich_help_panel=PANEL)
def act(
    task: TaskArg,
    obs: Annotated[
        str,
        typer.Option(
            "--obs",
            show_default=False,
            help="JSON file ('-': stdin) of {key: [[...], ...]} (the last To frames, oldest first, or one "
            'frame per key), or of a whole /act body {"obs": {...}, "seed": n}.',
        ),
    ],
    seed: Annotated[
        int | None,
        typer.Option(
            min=0, show_default=False, help="Noise seed (same seed, same actions). Default: random."
        ),
    ] = None,
    url: Url = None,
    token: Token = None,
) -> None:
    """Ask the service for an action chunk; print its answer as JSON (task, version, seed, actions).

    Example:

        sdp act lift --obs obs.json --seed 0
    """
    try:
        text = sys.stdin.read() if obs == "-" else Path(obs).read_text()
        body = json.loads(text)
    except (OSError, ValueError) as e:
        raise fail(f"cannot read observations from {obs}: {e}") from None
    if not isinstance(body, dict):
        raise fail(f"{obs} must hold a JSON object of observation keys")
    if isinstance(body.get("obs"), dict):
        seed = body.get("seed") if seed is None else seed
        body = body["obs"]
    with api_errors(), make_client(url, token) as client:
        answer = client.act_full(task, body, seed=seed)
    print_json(answer)
