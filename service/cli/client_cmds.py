"""Client commands for learning, evaluating and jobs: `sdp learn`, `evaluate`, `jobs`, `job`, `cancel`.

They talk to a running service over HTTP (`sdp.client.Client`): `--url` (or SDP_URL) picks it,
default http://127.0.0.1:8000, and SDP_TOKEN (or `--token`) is sent as a Bearer token. An API error
is printed as one line on stderr, and the exit code is 1.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer
from rich import box
from rich.table import Table

from service.cli import app
from service.cli.remote import (
    PANEL,
    AsJson,
    Mode,
    Status,
    TaskArg,
    Token,
    Url,
    api_errors,
    check_finished,
    console,
    fmt_int,
    follow_job,
    learn_summary,
    make_client,
    print_json,
    success_line,
)


@app.command(rich_help_panel=PANEL)
def learn(
    task: Annotated[
        str, typer.Argument(help="Task to teach, e.g. lift. A new name adds a task.", show_default=False)
    ],
    dataset: Annotated[
        str,
        typer.Option(
            "--dataset",
            "-d",
            show_default=False,
            help="Demonstrations: a local robomimic HDF5 file (uploaded first) or the id of an "
            "uploaded dataset.",
        ),
    ],
    mode: Annotated[
        Mode,
        typer.Option(
            help="auto: a base stage on an empty registry, continual otherwise. continual: new experts "
            "plus the task's router. transfer: train only the task's router on the existing experts.",
        ),
    ] = Mode.auto,
    steps: Annotated[
        int | None,
        typer.Option(min=1, show_default=False, help="Optimizer steps. Default: the worker's setting."),
    ] = None,
    obs_keys: Annotated[
        str | None,
        typer.Option(
            "--obs-keys",
            show_default=False,
            help="Comma-separated observation keys. Default: object, robot0_eef_pos, robot0_eef_quat, "
            "robot0_gripper_qpos.",
        ),
    ] = None,
    env: Annotated[
        str | None,
        typer.Option(show_default=False, help="robosuite env of the task. Default: the dataset's env_args."),
    ] = None,
    evaluate: Annotated[
        int | None,
        typer.Option(
            "--evaluate",
            min=0,
            show_default=False,
            help="Simulation episodes to evaluate after training. Default: none.",
        ),
    ] = None,
    eval_every: Annotated[
        int | None,
        typer.Option(
            "--eval-every",
            min=1,
            show_default=False,
            help="Record the stage's success curve: evaluate in simulation at step 0, every N steps and at "
            "the end (training pauses for it). Default: no curve.",
        ),
    ] = None,
    eval_episodes: Annotated[
        int | None,
        typer.Option(
            "--eval-episodes", min=1, show_default=False, help="Episodes per curve point. Default: 10."
        ),
    ] = None,
    new_experts: Annotated[
        int | None,
        typer.Option(
            "--new-experts",
            min=1,
            max=64,
            show_default=False,
            help="Experts per layer that a continual stage appends for the task. Default: the model's "
            "n_new_experts (4; the paper appends 8).",
        ),
    ] = None,
    adapters: Annotated[
        bool | None,
        typer.Option(
            "--adapters/--no-adapters",
            show_default=False,
            help="The task's own adapters. --adapters: a continual stage gets norm adapters and an obs MLP; "
            "--no-adapters: a transfer stage trains routers and a linear obs encoder only. Default: the "
            "stage's own (transfer: adapters; continual: none).",
        ),
    ] = None,
    own_trunk: Annotated[
        bool,
        typer.Option(
            "--own-trunk",
            help="A continual stage gives the task its own copy of the trunk's attention, condition encoder, "
            "embeddings and action projections, trained with its experts (older tasks keep the shared one). "
            "For a task far from the first one. Default: the shared, frozen trunk.",
        ),
    ] = False,
    trunk_rank: Annotated[
        int | None,
        typer.Option(
            "--trunk-rank",
            min=0,
            max=64,
            help="A continual or transfer stage gives the task its own rank-R update of the trunk's attention "
            "and condition encoder (8,448 R numbers on the default model; merged at inference, so no slower). "
            "0: none. Default: the stage's own.",
        ),
    ] = None,
    random_crop: Annotated[
        bool | None,
        typer.Option(
            "--random-crop/--no-random-crop",
            show_default=False,
            help="Camera tasks: train on random 76x76 crops of the 84x84 frames (Diffusion Policy's "
            "augmentation), or on the centre window the task acts on. Default: the centre window (image "
            "lift 1.00 against about 0.6 with random crops, docs/results.md).",
        ),
    ] = None,
    no_wait: Annotated[
        bool, typer.Option("--no-wait", help="Queue the job, print its id, and return at once.")
    ] = False,
    url: Url = None,
    token: Token = None,
) -> None:
    """Teach a task from demonstrations: upload, queue a learning stage, follow it live.

    Shows step/total, loss, samples/s and ETA; at the end, the new version and its parameter counts.
    Ctrl-C stops following and offers to cancel the job. Examples:

        sdp learn lift --dataset lift.hdf5
        sdp learn stack --dataset stack.hdf5 --mode transfer --steps 2000 --url http://gpu-box:8000
    """
    keys = [k.strip() for k in obs_keys.split(",") if k.strip()] if obs_keys else None
    with api_errors(), make_client(url, token) as client:
        job = client.learn(
            task,
            dataset,
            mode=mode,
            steps=steps,
            obs_keys=keys,
            env=env,
            evaluate_episodes=evaluate,
            eval_every=eval_every,
            eval_episodes=eval_episodes,
            new_experts=new_experts,
            adapters=adapters,
            own_trunk=own_trunk,
            trunk_rank=trunk_rank,
            random_crop=random_crop,
        )
        up = job.get("dataset")
        if isinstance(up, dict):
            console.print(
                f"uploaded {Path(dataset).name}: {up.get('n_demos')} demos, {fmt_int(up.get('n_samples'))} "
                f"samples, dataset {str(up.get('id', ''))[:12]}"
            )
        params = job.get("params") or {}
        details = ", ".join(f"{k} {params[k]}" for k in ("mode", "steps") if params.get(k) is not None)
        job_id = job["job_id"]
        console.print(f"queued job {job_id} ({job.get('kind', 'learn')}{', ' + details if details else ''})")
        if no_wait:
            console.print(f"follow it with: sdp job {job_id} --follow")
            return
        final = follow_job(client, job_id, task)
        check_finished(final)
        result = final.get("result") or {}
        version = result.get("version")
        lines = learn_summary(result)
        console.print(f"{task}: {lines[0]}; {served_note(client.task(task), version)}", markup=False)
        for line in lines[1:]:
            console.print(line, markup=False)
        eval_job = (final.get("result") or {}).get("evaluate_job")
        if eval_job:
            console.print(f"queued evaluation job {eval_job} ({evaluate} episodes)")
            done = follow_job(client, eval_job, f"{task} eval")
            check_finished(done)
            console.print(success_line(task, done.get("result") or {}, version))


def served_note(task: dict[str, Any], version: Any) -> str:
    """Whether the new version is the served one (it is not when the task's alias is pinned)."""
    if task.get("version") == version:
        return "now served"
    pinned = "pinned to" if task.get("pinned") else "serving"
    return f"not served: {task.get('name')} is {pinned} version {task.get('version')} (sdp alias to move it)"


@app.command("evaluate", rich_help_panel=PANEL)
def evaluate_cmd(
    task: TaskArg,
    episodes: Annotated[int, typer.Option("--episodes", "-n", min=1, help="Simulation episodes.")] = 50,
    max_steps: Annotated[
        int | None,
        typer.Option(min=1, show_default=False, help="Step cap per episode. Default: the task's own cap."),
    ] = None,
    seed: Annotated[
        int, typer.Option(min=0, help="Seed of the evaluation: episode i's placement depends on (seed, i).")
    ] = 0,
    no_wait: Annotated[
        bool, typer.Option("--no-wait", help="Queue the job, print its id, and return at once.")
    ] = False,
    url: Url = None,
    token: Token = None,
) -> None:
    """Evaluate a task's served policy in simulation and print its success rate with a 95% interval.

    Example:

        sdp evaluate lift --episodes 50
    """
    with api_errors(), make_client(url, token) as client:
        job = client.evaluate(task, episodes=episodes, max_steps=max_steps, seed=seed)
        job_id = job["job_id"]
        console.print(f"queued evaluation job {job_id} ({episodes} episodes, seed {seed})")
        if no_wait:
            console.print(f"follow it with: sdp job {job_id} --follow")
            return
        final = follow_job(client, job_id, f"{task} eval")
        check_finished(final)
        result = final.get("result") or {}
        console.print(success_line(task, result, result.get("version")), soft_wrap=True)


# -- jobs -----------------------------------------------------------------------------------------


@app.command("jobs", rich_help_panel=PANEL)
def jobs_cmd(
    status: Annotated[
        Status | None,
        typer.Option(
            show_default=False,
            help="Only jobs with this status. Default: all.",
        ),
    ] = None,
    task: Annotated[str | None, typer.Option(show_default=False, help="Only this task's jobs.")] = None,
    as_json: AsJson = False,
    url: Url = None,
    token: Token = None,
) -> None:
    """List jobs, newest first.

    Example:

        sdp jobs --status running
    """
    with api_errors(), make_client(url, token) as client:
        jobs = client.jobs(status=status.value if status else None, task=task)
    if as_json:
        print_json(jobs)
        return
    if not jobs:
        console.print("no jobs")
        return
    # the whole id (`sdp job ID` needs it); loss, times and errors: `sdp job ID` or --json
    table = Table(box=box.SIMPLE_HEAD, pad_edge=False)
    table.add_column("id", no_wrap=True, min_width=36)
    for name in ("kind", "task", "status", "progress"):
        table.add_column(name, no_wrap=True)
    for j in jobs:
        p = j.get("progress") or {}
        step, total = p.get("step"), p.get("total_steps")
        table.add_row(j["id"], j["kind"], j["task"], j["status"], f"{step or 0}/{total}" if total else "-")
    console.print(table)


@app.command("job", rich_help_panel=PANEL)
def job_cmd(
    job_id: Annotated[str, typer.Argument(help="Job id (from sdp jobs).", show_default=False)],
    follow: Annotated[bool, typer.Option("--follow", "-f", help="Follow it live until it ends.")] = False,
    as_json: AsJson = False,
    url: Url = None,
    token: Token = None,
) -> None:
    """Show one job; with --follow, its live progress until it ends.

    Example:

        sdp job 3f2b8c1e-6a4d-4f0e-9b7a-2c5d8e1f0a3b --follow
    """
    with api_errors(), make_client(url, token) as client:
        job = follow_job(client, job_id, job_id[:8]) if follow else client.job(job_id)
    if as_json:
        print_json(job)
        return
    p = job.get("progress") or {}
    console.print(f"job {job['id']}: {job['kind']} {job['task']}, {job['status']}", soft_wrap=True)
    if p.get("total_steps"):
        console.print(f"progress: {p.get('step')}/{p['total_steps']}")
    if job.get("error"):
        console.print(f"error: {job['error']}", markup=False, soft_wrap=True)
    if job.get("result") is not None:
        if job["kind"] == "evaluate" and "success_rate" in job["result"]:
            console.print(success_line(job["task"], job["result"], job["result"].get("version")))
        elif "version" in job["result"]:
            for line in learn_summary(job["result"]):
                console.print(line, markup=False)
        else:
            console.print(f"result: {json.dumps(job['result'], default=str)}", markup=False)
    if follow:
        check_finished(job)


@app.command(rich_help_panel=PANEL)
def cancel(
    job_id: Annotated[str, typer.Argument(help="Job id (from sdp jobs).", show_default=False)],
    url: Url = None,
    token: Token = None,
) -> None:
    """Cancel a queued or running job (a running stage stops between steps).

    Example:

        sdp cancel 3f2b8c1e-6a4d-4f0e-9b7a-2c5d8e1f0a3b
    """
    with api_errors(), make_client(url, token) as client:
        job = client.cancel(job_id)
    console.print(f"job {job_id}: {job.get('status', 'cancel requested')}")


# -- tasks ----------------------------------------------------------------------------------------
