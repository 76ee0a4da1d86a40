"""Add camera frames to a robomimic file by replaying its recorded states (robomimic's
dataset_states_to_obs path), across processes.

    render_states("lift.hdf5", "lift_im84.hdf5", Cameras(("agentview", "robot0_eye_in_hand")), workers=2)

The output is a copy of the input plus `data/demo_i/obs/<camera>_image` for each demo (an existing
key of the same name is replaced) and the cameras recorded in `data.attrs["env_args"]`. For each demo
the env is reloaded from its `model_file` when that differs from the env rebuilt from the file's
env_args (our own files: it does not), then each recorded state is set and rendered
(SimEnv.render_state). Frames are a function of the state, so they equal the frames recorded live.

Each worker process builds its env once and writes each demo's frames, compressed, to a shard file of
its own; this process copies the shards' compressed chunks into the output as they complete. Nothing
but paths and names crosses a process boundary.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sdp.data.images import write_frames
from sdp.data.robomimic import read_demos
from sdp.data.types import DatasetError
from sdp.sim.cameras import Cameras, RenderOptions

ProgressFn = Callable[[int, int], None]  # (demos done, demos in all)


@dataclass(frozen=True)
class RenderStats:
    demos: int  # demos rendered
    frames: int  # states rendered (each one frame per camera)
    workers: int  # processes that rendered, this one included when 1
    wall_time: float  # seconds, from opening the input to closing the output

    @property
    def states_per_s(self) -> float:
        return self.frames / self.wall_time if self.wall_time > 0 else 0.0


def render_states(
    in_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    cameras: Cameras,
    *,
    workers: int = 1,
    progress: ProgressFn | None = None,
) -> RenderStats:
    """Write `out_path`: `in_path` plus the frames of `cameras` rendered from each demo's states.

    Raises DatasetError (naming the field) for a file that fails validation or a demo without states.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    t0 = time.perf_counter()
    demos = read_demos(in_path)  # validated; states and model files, no frames
    for ep in demos.episodes:
        if ep.states is None:
            raise DatasetError(
                f"{ep.name} has no states to render from (data/{ep.name}/states)",
                field=f"data/{ep.name}/states",
            )
    if Path(in_path).resolve() == Path(out_path).resolve():
        raise ValueError("the output must be another file than the input")
    env_args = demos.env_args
    names = [ep.name for ep in demos.episodes]
    workers = min(workers, len(names))
    shutil.copyfile(in_path, out_path)
    try:
        with tempfile.TemporaryDirectory(prefix="sdp-render-", dir=Path(out_path).parent) as tmp:
            tasks = [(os.fspath(in_path), name, os.path.join(tmp, f"{name}.hdf5")) for name in names]
            job = (json.dumps(env_args), _cameras_json(cameras))
            with h5py.File(out_path, "a") as out:
                for done, (name, shard) in enumerate(_run(tasks, job, workers), start=1):
                    _merge(out, name, shard, cameras)
                    os.unlink(shard)
                    if progress:
                        progress(done, len(names))
                out["data"].attrs["env_args"] = json.dumps(cameras.record(env_args))
    except BaseException:
        Path(out_path).unlink(missing_ok=True)  # no half-rendered output
        raise
    return RenderStats(len(names), demos.n_samples, workers, time.perf_counter() - t0)


def _run(tasks: list[tuple[str, str, str]], job: tuple[str, str], workers: int):
    """Yield (demo name, shard path) as demos complete, in this process or in `workers` others."""
    if workers == 1:
        _init(*job)
        try:
            for task in tasks:
                yield _render_demo(task)
        finally:
            _close()
        return
    ctx = mp.get_context("spawn")  # a fresh interpreter: no GL context or sim inherited by fork
    with ctx.Pool(workers, initializer=_init, initargs=job) as pool:
        yield from pool.imap_unordered(_render_demo, tasks)


def _merge(out: h5py.File, name: str, shard: str, cameras: Cameras) -> None:
    obs = out[f"data/{name}/obs"]
    with h5py.File(shard, "r") as src:
        for key in cameras.keys:
            if key in obs:
                del obs[key]
            src.copy(src[key], obs, name=key)  # the compressed chunks, as they are


# -- worker side -------------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}  # this process's env, built once by _init


def _init(env_args_json: str, cameras_json: str) -> None:
    from sdp.sim.envs import make_env_from_args

    _WORKER["env"] = make_env_from_args(json.loads(env_args_json), cameras=_cameras_from_json(cameras_json))


def _close() -> None:
    env = _WORKER.pop("env", None)
    if env is not None:
        env.close()


def _render_demo(task: tuple[str, str, str]) -> tuple[str, str]:
    in_path, name, shard = task
    env = _WORKER["env"]
    with h5py.File(in_path, "r") as f:
        g = f[f"data/{name}"]
        states = np.asarray(g["states"], dtype=np.float64)
        model = g.attrs.get("model_file")
    if isinstance(model, bytes):
        model = model.decode()
    if model is not None and model != env.model_xml():
        env.load_model_xml(model)
    frames: dict[str, list[np.ndarray]] = {k: [] for k in env.cameras.keys}
    for state in states:
        for key, img in env.render_state(state).items():
            frames[key].append(img)
    with h5py.File(shard, "w") as out:
        for key, imgs in frames.items():
            write_frames(out, key, np.stack(imgs))
    return name, shard


def _cameras_json(cameras: Cameras) -> str:
    return json.dumps(
        {
            "names": list(cameras.names),
            "height": cameras.height,
            "width": cameras.width,
            "options": cameras.options.to_json(),
        }
    )


def _cameras_from_json(text: str) -> Cameras:
    d = json.loads(text)
    return Cameras(
        tuple(d["names"]), int(d["height"]), int(d["width"]), RenderOptions.from_json(d["options"])
    )
