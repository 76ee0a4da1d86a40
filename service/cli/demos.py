"""`sdp demos`: make demonstration datasets (robomimic HDF5) with the scripted demonstrators."""

from __future__ import annotations

from pathlib import Path

import typer

from service.cli import app

demos_app = typer.Typer(
    help="Make robomimic-format demonstration datasets in simulation.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(
    demos_app,
    name="demos",
    help="Make demonstration datasets (robomimic HDF5) with scripted demonstrators in robosuite.",
)

# the tasks of sdp.sim.scripted.SCRIPTS, listed here so that `--help` does not import the simulator
TASK_NAMES = ("lift", "can", "square", "stack", "milk", "bread", "cereal")


@demos_app.command("generate")
def generate(
    task: str = typer.Option(
        ...,
        "--task",
        "-t",
        help=f"Task to demonstrate: one of {', '.join(TASK_NAMES)} (robosuite, Panda arm).",
    ),
    episodes: int = typer.Option(
        100, "--episodes", "-n", min=1, help="Episodes to attempt; only the successful ones are kept."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Output file (robomimic HDF5, e.g. lift.hdf5); overwritten if it exists."
    ),
    seed: int = typer.Option(
        0, "--seed", help="Seed of the run: episode i's initial placement depends only on (seed, i)."
    ),
    noise: float = typer.Option(
        0.05,
        "--noise",
        min=0.0,
        help="Std of Gaussian noise added to the executed arm actions (units of the [-1, 1] action; "
        "1 = 5 cm or 0.5 rad per step). The clean action is recorded, so demos show recoveries. 0: none.",
    ),
    jitter: float = typer.Option(
        0.5,
        "--jitter",
        min=0.0,
        max=1.0,
        help="Per-episode waypoint variation in [0, 1]: grasp point up to ~4 mm, heights up to ~2 cm, "
        "speed up to 20% at 1. 0: one fixed plan per placement.",
    ),
    max_steps: int | None = typer.Option(
        None, "--max-steps", min=1, help="Step cap per episode at 20 Hz (default: the task's own cap)."
    ),
    valid_fraction: float = typer.Option(
        0.1, "--valid-fraction", min=0.0, max=0.99, help="Fraction of kept demos listed in mask/valid."
    ),
    cameras: str | None = typer.Option(
        None,
        "--cameras",
        help="Record camera frames too: comma-separated robosuite camera names, e.g. "
        "agentview,robot0_eye_in_hand (stored as <camera>_image). Default: no cameras, state only.",
    ),
    image_size: int = typer.Option(
        84, "--image-size", min=1, help="Height and width of the camera frames, in pixels (with --cameras)."
    ),
    workers: int = typer.Option(
        1,
        "--workers",
        "-w",
        min=1,
        help="Processes rolling out episodes, each with its own env; the file is the same whatever the "
        "number (an episode depends only on --seed and its index).",
    ),
    object_seeds: int = typer.Option(
        1,
        "--object-seeds",
        min=1,
        help="Spread the episodes over this many envs, built with seeds --seed onwards. robosuite draws "
        "some objects' sizes when it builds an env (Lift's cube), so one env's demos all show one object: "
        "give camera demos several.",
    ),
) -> None:
    """Run a scripted demonstrator and write the successful episodes as a robomimic HDF5 file.

    The file has data/demo_i/{obs/<key>, actions, rewards, dones, states}, the env_args needed to
    rebuild the environment, each demo's model_file, and mask/train and mask/valid. With --cameras,
    also data/demo_i/obs/<camera>_image, uint8 (T, H, W, 3), upright as in robomimic. Example:

        sdp demos generate --task lift --episodes 100 --out lift.hdf5
        sdp demos generate --task can --episodes 100 --workers 2 --out can.hdf5
        sdp demos generate --task lift --episodes 50 --cameras agentview,robot0_eye_in_hand --object-seeds 10 --out lift_im84.hdf5
    """
    import logging
    import time

    # robosuite warns at import about optional extras (private macros, robosuite_models, mink)
    # that this command does not use; keep its errors only
    logging.getLogger("robosuite_logs").addFilter(lambda record: record.levelno >= logging.ERROR)

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from sdp.data.robomimic import write_demos
    from sdp.sim.envs import TASKS
    from sdp.sim.scripted import collect_demos

    console = Console()
    if task not in TASK_NAMES:
        raise typer.BadParameter(
            f"unknown task {task!r}: expected one of {', '.join(TASK_NAMES)}", param_hint="--task"
        )
    cams = _cameras(cameras, image_size) if cameras is not None else None
    t0 = time.perf_counter()
    with Progress(
        TextColumn(f"[bold]{task}[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("kept {task.fields[kept]}"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    ) as bar:
        job = bar.add_task("episodes", total=episodes, kept=0)

        def progress(done: int, total: int, kept: int) -> None:
            bar.update(job, completed=done, kept=kept)

        try:
            demos, stats = collect_demos(
                task,
                episodes,
                seed=seed,
                noise=noise,
                jitter=jitter,
                max_steps=max_steps,
                progress=progress,
                cameras=cams,
                workers=workers,
                object_seeds=object_seeds,
            )
        except ValueError as exc:  # e.g. a camera the env does not have, too many object seeds
            hint = "--object-seeds" if "object_seeds" in str(exc) else "--cameras"
            raise typer.BadParameter(str(exc), param_hint=hint) from None
    if not demos.episodes:
        console.print(f"[red]no successful episode out of {stats.attempted}; nothing written[/red]")
        raise typer.Exit(code=1)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_demos(out, demos, valid_fraction=valid_fraction, seed=seed)
    wall = time.perf_counter() - t0
    cap = max_steps or TASKS[task].max_steps
    console.print(
        f"kept {stats.kept}/{stats.attempted} episodes (success rate {100 * stats.success_rate:.1f}%), "
        f"mean length {stats.mean_length:.1f} steps (cap {cap}), {demos.n_samples} samples, "
        f"wall time {wall:.1f} s -> {out}"
    )


@demos_app.command("render")
def render(
    dataset: Path = typer.Argument(
        ..., help="A robomimic HDF5 file with data/demo_i/states (e.g. a state-only one)."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Output file: the input plus the frames; overwritten if it exists."
    ),
    cameras: str = typer.Option(
        "agentview,robot0_eye_in_hand",
        "--cameras",
        help="Comma-separated robosuite camera names to render (stored as <camera>_image).",
    ),
    image_size: int = typer.Option(
        84, "--image-size", min=1, help="Height and width of the frames, in pixels."
    ),
    workers: int = typer.Option(1, "--workers", "-w", min=1, help="Processes rendering demos in parallel."),
) -> None:
    """Add camera frames to an existing file by replaying its recorded states (robomimic's
    dataset_states_to_obs): each demo's model_file is loaded when it differs from the env its
    env_args build, each state is set and rendered. The frames equal those recorded live. Example:

        sdp demos render lift.hdf5 --cameras agentview,robot0_eye_in_hand --image-size 84 --workers 2 --out lift_im84.hdf5
    """
    import logging

    logging.getLogger("robosuite_logs").addFilter(lambda record: record.levelno >= logging.ERROR)

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from sdp.data.types import DatasetError
    from sdp.sim.render_states import render_states

    console = Console()
    cams = _cameras(cameras, image_size)
    if not dataset.exists():
        raise typer.BadParameter(f"no such file: {dataset}", param_hint="DATASET")
    out.parent.mkdir(parents=True, exist_ok=True)
    with Progress(
        TextColumn("[bold]render[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("demos"),
        TimeRemainingColumn(),
        console=console,
    ) as bar:
        job = bar.add_task("demos", total=None)

        def progress(done: int, total: int) -> None:
            bar.update(job, completed=done, total=total)

        try:
            stats = render_states(dataset, out, cams, workers=workers, progress=progress)
        except DatasetError as exc:
            console.print(f"[red]{dataset}: {exc} ({exc.field})[/red]")
            raise typer.Exit(code=2) from None
        except ValueError as exc:  # e.g. a camera the env does not have
            raise typer.BadParameter(str(exc), param_hint="--cameras") from None
    console.print(
        f"rendered {stats.frames} states x {len(cams.names)} cameras of {stats.demos} demos at "
        f"{image_size}x{image_size} in {stats.wall_time:.1f} s ({stats.states_per_s:.1f} states/s, "
        f"{stats.workers} workers) -> {out}"
    )


def _cameras(text: str, size: int):  # -> sdp.sim.cameras.Cameras (imported late: --help stays fast)
    from sdp.sim.cameras import Cameras, parse_cameras

    names = parse_cameras(text)
    if not names:
        raise typer.BadParameter("name at least one camera, e.g. agentview", param_hint="--cameras")
    try:
        return Cameras(names, size, size)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--cameras") from None
