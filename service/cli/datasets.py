"""`sdp datasets`: bring LeRobotDatasets in and take datasets out.

- `import DIR|REPO_ID`: read a LeRobotDataset (v3.0 or v2.1; a repo id is the folder
  $HF_LEROBOT_HOME/<repo_id>, nothing is downloaded), write it as the project's robomimic HDF5, and
  upload that to the service (or, with --out, keep the file).
- `export ID|FILE --format lerobot-v3 --out DIR`: an uploaded dataset (or a local HDF5 file) as a
  LeRobotDataset v3.0 folder.
- `list`: the uploaded datasets.
"""

from __future__ import annotations

import json
import tempfile
from enum import Enum
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from service.cli import app
from service.cli.remote import AsJson, Token, Url, api_errors, console, fail, fmt_int, make_client, print_json

datasets_app = typer.Typer(
    help="Import LeRobotDatasets (v3.0, v2.1) and export datasets as LeRobotDataset v3.0.",
    no_args_is_help=True,
    add_completion=False,
)
app.add_typer(
    datasets_app,
    name="datasets",
    help="Import a LeRobotDataset (folder or repo id), export a dataset as LeRobotDataset v3.0, list datasets.",
)

EXIT_INVALID = 2  # a malformed dataset


class Format(str, Enum):
    lerobot_v3 = "lerobot-v3"


class Codec(str, Enum):
    av1 = "av1"
    h264 = "h264"


def _bar(label: str) -> Progress:
    return Progress(
        TextColumn(f"[bold]{label}[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes"),
        TimeRemainingColumn(),
        console=console,
    )


def parse_map(text: str | None) -> dict[str, str] | None:
    """`observation.images.top=agentview_image,observation.state=` (an empty key drops a feature),
    or a JSON object."""
    if not text:
        return None
    if text.lstrip().startswith("{"):
        from sdp.data.lerobot.convert import parse_keys

        return parse_keys(text)
    out: dict[str, str] = {}
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        name, sep, key = part.partition("=")
        if not sep or not name.strip():
            raise typer.BadParameter(f"expected FEATURE=KEY pairs, got {part!r}", param_hint="--map")
        out[name.strip()] = key.strip()
    return out


@datasets_app.command("import")
def import_cmd(
    source: Annotated[
        str,
        typer.Argument(
            help="A LeRobotDataset folder (v3.0 or v2.1), or a repo id such as lerobot/svla_so101_pickplace, "
            "meaning $HF_LEROBOT_HOME/<repo_id> (default ~/.cache/huggingface/lerobot). Nothing is "
            "downloaded.",
            show_default=False,
        ),
    ],
    episodes: Annotated[
        str | None,
        typer.Option(
            "--episodes", "-e", show_default=False, help="Episodes to import, e.g. 0,2,5-9. Default: all."
        ),
    ] = None,
    key_map: Annotated[
        str | None,
        typer.Option(
            "--map",
            show_default=False,
            help="Rename features: FEATURE=KEY pairs, comma-separated (or a JSON object). Defaults: "
            "observation.state and other observation.* numbers keep their names, "
            "observation.images.<cam> becomes <cam>_image, action is the actions. FEATURE=actions picks "
            "another action feature; FEATURE= (empty) drops one.",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            show_default=False,
            help="Write the robomimic HDF5 file here and stop (no upload). Default: upload to the service.",
        ),
    ] = None,
    url: Url = None,
    token: Token = None,
) -> None:
    """Import a LeRobotDataset: check it as strictly as an HDF5 upload, convert it to the project's
    robomimic HDF5 (state under its LeRobot name, cameras as <cam>_image, action names kept), and
    upload it; prints the dataset id to pass to `sdp learn TASK --dataset ID`. Examples:

        sdp datasets import lerobot/svla_so101_pickplace
        sdp datasets import ./my_so101_data --episodes 0-49 --map observation.images.up=top_image
        sdp datasets import ./my_so101_data --out so101.hdf5
    """
    from sdp.data.lerobot.convert import import_to_hdf5
    from sdp.data.lerobot.episodes import parse_episodes
    from sdp.data.types import DatasetError

    try:
        eps = parse_episodes(episodes) if episodes else None
        keys = parse_map(key_map)
        with tempfile.TemporaryDirectory(prefix="sdp-import-") as tmp:
            target = out if out is not None else Path(tmp) / f"{Path(source).name or 'dataset'}.hdf5"
            target.parent.mkdir(parents=True, exist_ok=True)
            with _bar("import") as bar:
                job = bar.add_task("episodes", total=None)
                summary = import_to_hdf5(
                    source,
                    target,
                    eps,
                    keys,
                    progress=lambda n, total: bar.update(job, completed=n, total=total),
                )
            console.print(_summary_line(summary), markup=False)
            if out is not None:
                console.print(f"wrote {out}")
                return
            with api_errors(), make_client(url, token) as client:
                up = client.upload_dataset(target)
            console.print(f"uploaded: dataset {up['id']}")
            console.print(f"teach a task with it: sdp learn TASK --dataset {up['id']}", markup=False)
    except DatasetError as e:
        raise fail(f"{source}: {e} (field: {e.field})", EXIT_INVALID) from None


def _summary_line(s: dict[str, Any]) -> str:
    obs = ", ".join(f"{k} ({d})" for k, d in (s.get("obs_dims") or {}).items())
    cams = ", ".join(f"{k} {'x'.join(map(str, v))}" for k, v in (s.get("image_shapes") or {}).items())
    meta = s.get("lerobot") or {}
    return (
        f"{s['n_demos']} episodes, {fmt_int(s['n_samples'])} frames at {meta.get('fps', '?')} fps; "
        f"obs: {obs or '-'}; cameras: {cams or '-'}; actions: {s['action_dim']}"
        + (f" ({', '.join(s['action_names'])})" if s.get("action_names") else "")
    )


@datasets_app.command("export")
def export_cmd(
    dataset: Annotated[
        str,
        typer.Argument(
            help="An uploaded dataset's id (sha256), or a local robomimic HDF5 file.", show_default=False
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out", "-o", show_default=False, help="The folder to write (must not exist or be empty)."
        ),
    ],
    fmt: Annotated[Format, typer.Option("--format", help="The output format.")] = Format.lerobot_v3,
    images: Annotated[
        bool,
        typer.Option(
            "--images",
            help="Store camera frames as PNG inside the parquet (exact, larger) instead of as video.",
        ),
    ] = False,
    codec: Annotated[
        Codec, typer.Option("--video-codec", help="Video codec: av1 (LeRobot's default, libsvtav1) or h264.")
    ] = Codec.av1,
    crf: Annotated[
        int | None,
        typer.Option(
            min=0,
            max=63,
            show_default=False,
            help="Video quality (lower is better). Default: 30 for av1, 23 for h264.",
        ),
    ] = None,
    fps: Annotated[
        float | None,
        typer.Option(
            min=0.001,
            show_default=False,
            help="Frames per second. Default: the source's, else its env's control_freq, else 20.",
        ),
    ] = None,
    state_keys: Annotated[
        str | None,
        typer.Option(
            "--state-keys",
            show_default=False,
            help="Low-dim keys also written, concatenated in this order, as observation.state (what "
            "LeRobot's policies read), comma-separated; 'none' for none. Default: object, robot0_eef_pos, "
            "robot0_eef_quat, robot0_gripper_qpos when the dataset has them all.",
        ),
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a non-empty --out folder.")] = False,
    url: Url = None,
    token: Token = None,
) -> None:
    """Export a dataset as a LeRobotDataset v3.0 folder (meta/info.json, stats, tasks, episodes,
    data parquet, AV1 videos) that LeRobot loads: the robosuite demos made here become usable by
    LeRobot users, and importing the export gives back the same arrays. Examples:

        sdp datasets export 3f2b...e1 --format lerobot-v3 --out lift_lerobot
        sdp datasets export lift.hdf5 --format lerobot-v3 --out lift_lerobot --images
    """
    from sdp.data.lerobot import write_lerobot
    from sdp.data.robomimic import read_demos
    from sdp.data.types import DatasetError

    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise fail(f"{out} exists and is not empty (use --overwrite to replace it)")
    with tempfile.TemporaryDirectory(prefix="sdp-export-") as tmp:
        local = Path(dataset)
        if not local.is_file():
            with api_errors(), make_client(url, token) as client:
                data = client.request(
                    "GET", f"/datasets/{dataset}/file", timeout=client.upload_timeout
                ).content
            local = Path(tmp) / "dataset.hdf5"
            local.write_bytes(data)
        try:
            demos = read_demos(local, images="read")
            with _bar("export") as bar:
                job = bar.add_task("episodes", total=len(demos.episodes))
                write_lerobot(
                    demos,
                    out,
                    fps=fps,
                    images=images,
                    codec=codec.value,
                    crf=crf,
                    overwrite=overwrite,
                    state_keys=_state_keys(state_keys),
                    progress=lambda n, total: bar.update(job, completed=n),
                )
        except DatasetError as e:
            raise fail(f"{dataset}: {e} (field: {e.field})", EXIT_INVALID) from None
    info = json.loads((out / "meta" / "info.json").read_text())
    console.print(
        f"wrote {out} ({fmt.value}): {info['total_episodes']} episodes, {fmt_int(info['total_frames'])} frames "
        f"at {info['fps']:g} fps, features {', '.join(k for k in info['features'] if '.' in k or k == 'action')}",
        markup=False,
    )


def _state_keys(text: str | None) -> list[str] | None:
    if text is None:
        return None
    return [] if text.strip().lower() == "none" else [k.strip() for k in text.split(",") if k.strip()]


@datasets_app.command("list")
def list_cmd(as_json: AsJson = False, url: Url = None, token: Token = None) -> None:
    """List the uploaded datasets, newest first.

    Example:

        sdp datasets list
    """
    with api_errors(), make_client(url, token) as client:
        rows = client.request("GET", "/datasets").json()
    if as_json:
        print_json(rows)
        return
    if not rows:
        console.print(
            "no datasets yet: upload one with sdp datasets import DIR or sdp learn TASK --dataset FILE"
        )
        return
    table = Table("id", "file", "demos", "samples", "obs keys (dims)", "action dim")
    for d in rows:
        keys = ", ".join(f"{k} ({v})" for k, v in (d.get("obs_keys") or {}).items())
        table.add_row(
            d["id"],
            d.get("filename") or "-",
            str(d["n_demos"]),
            fmt_int(d["n_samples"]),
            keys,
            str(d["action_dim"]),
        )
    console.print(table)
