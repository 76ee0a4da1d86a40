"""What camera frames cost on this machine (software EGL rendering), and what each speed-up saves.

    .venv/bin/python benchmarks/render.py [--size 84] [--rounds 5] [--frames 6] [--demos 4]

Three measurements, in one run, so that their ratios compare like with like:

1. Frame render time per camera (ms, median over interleaved rounds; min beside it), for robosuite's
   renderer defaults, each speed-up of sdp.sim.cameras.RenderOptions applied alone on top of them,
   and all of them (the default RenderOptions). The same recorded lift states are rendered by every
   configuration; rounds alternate between configurations, so background load hits all alike.
2. A control step with both cameras: robosuite's own camera observables (use_camera_obs=True; they
   render inside env.step and again at each of SimEnv's two refreshes) against sdp.sim.cameras
   (only the cameras asked for, once per state), and no cameras at all.
3. Rendering a state-only file from its states (sdp.sim.render_states): states/s with 1 process and
   2 processes, each also with llvmpipe held to one thread per process (LP_NUM_THREADS=1; by default
   it rasterizes with a thread per core, so one process already uses both cores), plus the stored
   size of the frames, gzip (what we write) against lzf and no compression.

Prints Markdown tables and writes benchmarks/results/render.json with the CPU model and load average.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdp.data.robomimic import read_demos, write_demos  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.sim.cameras import ROBOSUITE_DEFAULTS, Cameras, RenderOptions  # noqa: E402
from sdp.sim.envs import SimEnv, env_args, make_env  # noqa: E402
from sdp.sim.render_states import render_states  # noqa: E402
from sdp.sim.scripted import collect_demos  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "render.json"
CAMERAS = ("agentview", "robot0_eye_in_hand")
SPEEDUPS = {  # RenderOptions field -> its value when the speed-up is on
    "frame_sized_buffer": True,
    "multisample": False,
    "reflections": False,
    "skybox": False,
    "shadows": False,
    "scene_lights": False,
}


def configs() -> dict[str, RenderOptions]:
    out = {"robosuite defaults": ROBOSUITE_DEFAULTS}
    for name, value in SPEEDUPS.items():
        out[f"+ {name}={value}"] = dataclasses.replace(ROBOSUITE_DEFAULTS, **{name: value})
    out["sdp default (all but scene_lights)"] = RenderOptions()
    out["sdp default + scene_lights=False"] = RenderOptions(scene_lights=False)
    return out


def frame_times(states: np.ndarray, size: int, rounds: int, n_frames: int) -> list[dict]:
    envs = {
        name: make_env("lift", 0, cameras=Cameras(CAMERAS, size, size, opts))
        for name, opts in configs().items()
    }
    picks = states[np.linspace(0, len(states) - 1, n_frames).astype(int)]
    times: dict[tuple[str, str], list[float]] = {}
    for env in envs.values():
        env.render_state(picks[0])  # warm up: GL context, shaders, textures
    for _ in range(rounds):
        for name, env in envs.items():
            for cam in CAMERAS:
                r = env.renderer
                assert r is not None
                only = dataclasses.replace(r.cameras, names=(cam,))
                r.cameras = only
                t0 = time.perf_counter()
                for s in picks:
                    env.render_state(s)
                times.setdefault((name, cam), []).append((time.perf_counter() - t0) / len(picks) * 1e3)
                r.cameras = dataclasses.replace(only, names=CAMERAS)
    base = envs["robosuite defaults"].render_state(picks[-1])
    rows = []
    for name, env in envs.items():
        last = env.render_state(picks[-1])
        for cam in CAMERAS:
            ms = times[(name, cam)]
            key = f"{cam}_image"
            rows.append(
                {
                    "config": name,
                    "camera": cam,
                    "ms_median": float(np.median(ms)),
                    "ms_min": float(np.min(ms)),
                    "pixels_changed_vs_robosuite": int((last[key] != base[key]).any(-1).sum()),
                }
            )
        env.close()
    return rows


def step_times(size: int, n_steps: int) -> list[dict]:
    import robosuite

    action = np.r_[np.full(3, 0.2), np.zeros(3), -1.0]
    kwargs = env_args("lift", 0)["env_kwargs"]
    kwargs.update(
        has_offscreen_renderer=True,
        use_camera_obs=True,
        camera_names=list(CAMERAS),
        camera_heights=size,
        camera_widths=size,
    )
    own = SimEnv(robosuite.make("Lift", **kwargs), env_args("lift", 0))
    envs = {
        "no cameras (physics + low-dim obs)": make_env("lift", 0),
        "robosuite camera observables": own,
        "sdp.sim.cameras, robosuite render defaults": make_env(
            "lift", 0, cameras=Cameras(CAMERAS, size, size, ROBOSUITE_DEFAULTS)
        ),
        "sdp.sim.cameras, sdp default options": make_env("lift", 0, cameras=Cameras(CAMERAS, size, size)),
    }
    times: dict[str, list[float]] = {}
    for _ in range(3):
        for name, env in envs.items():
            env.reset(0)
            if env is own:  # robosuite renders with whichever GL context is current: make it its own
                own.env.sim._render_context_offscreen.gl_ctx.make_current()
            t0 = time.perf_counter()
            for _ in range(n_steps):
                env.step(action)
            times.setdefault(name, []).append((time.perf_counter() - t0) / n_steps * 1e3)
    for env in envs.values():
        env.close()
    return [
        {"setup": k, "ms_per_step_median": float(np.median(v)), "ms_per_step_min": float(np.min(v))}
        for k, v in times.items()
    ]


ROWS = (  # (label, processes, LP_NUM_THREADS): llvmpipe rasterizes with one thread per core by default
    ("1 process", 1, None),
    ("1 process, LP_NUM_THREADS=1", 1, "1"),
    ("2 processes", 2, None),
    ("2 processes, LP_NUM_THREADS=1", 2, "1"),
)


def throughput(n_demos: int, size: int, tmp: Path) -> tuple[list[dict], list[dict]]:
    """Each row in a fresh interpreter (llvmpipe reads LP_NUM_THREADS once per process); its wall
    time includes building the env in each rendering process, as `sdp demos render` pays it."""
    import subprocess

    demos, _ = collect_demos("lift", n_demos, seed=0, noise=0.05, jitter=0.5)
    src = tmp / "state_only.hdf5"
    write_demos(src, demos)
    rows = []
    for label, workers, lp in ROWS:
        env = dict(os.environ)
        env.pop("LP_NUM_THREADS", None)
        if lp is not None:
            env["LP_NUM_THREADS"] = lp
        out = tmp / f"out_{workers}_{lp}.hdf5"
        cmd = [sys.executable, __file__, "--render-row", str(src), str(out), str(workers), str(size)]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        st = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append({"setup": label, **st, "frames_per_s": st["states_per_s"] * len(CAMERAS)})
    return rows, storage(tmp / "out_1_None.hdf5", src, tmp)


def render_row(src: str, out: str, workers: int, size: int) -> None:
    st = render_states(src, out, Cameras(CAMERAS, size, size), workers=workers)
    row = {"workers": st.workers, "demos": st.demos, "states": st.frames, "wall_s": st.wall_time}
    print(json.dumps({**row, "states_per_s": st.states_per_s}))


def storage(rendered: Path, src: Path, tmp: Path) -> list[dict]:
    import h5py

    frames = read_demos(rendered, images="read").episodes[0].images
    rows = []
    for label, kw in (("gzip 4 (written)", {"compression": "gzip", "compression_opts": 4}),
                      ("lzf", {"compression": "lzf"}), ("none", {})):  # fmt: skip
        path = tmp / f"store_{label.split()[0]}.hdf5"
        with h5py.File(path, "w") as f:
            for k, v in frames.items():
                f.create_dataset(k, data=v, chunks=(1, *v.shape[1:]), **kw)
        n = sum(len(v) for v in frames.values())
        with h5py.File(path) as f:
            t0 = time.perf_counter()
            for k in frames:
                for i in range(len(frames[k])):
                    f[k][i]
            read_ms = (time.perf_counter() - t0) / n * 1e3
        raw = sum(v.nbytes for v in frames.values())
        on_disk = path.stat().st_size
        rows.append(
            {
                "storage": label,
                "bytes_per_frame": on_disk / n,
                "ratio_vs_raw": raw / on_disk,
                "read_ms_per_frame": read_ms,
            }
        )
    rows.append({"storage": "state-only source file", "bytes": src.stat().st_size})
    return rows


def table(rows: list[dict], cols: list[str]) -> str:
    def fmt(v):
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


MD: list[str] = []


def emit(text: str) -> None:
    """Print, and keep for benchmarks/results/render.md."""
    print(text)
    MD.append(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--frames", type=int, default=4, help="states rendered per configuration per round")
    ap.add_argument("--steps", type=int, default=10, help="control steps per setup per round")
    ap.add_argument("--demos", type=int, default=12, help="lift demos in the state-only file rendered")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument(
        "--render-row", nargs=4, metavar=("SRC", "OUT", "WORKERS", "SIZE"), help=argparse.SUPPRESS
    )
    args = ap.parse_args()
    if args.render_row:
        src, out, workers, size = args.render_row
        render_row(src, out, int(workers), int(size))
        return
    t_start = time.perf_counter()
    load_before = os.getloadavg()

    demos, _ = collect_demos("lift", 1, seed=0, noise=0.05, jitter=0.5)
    frames = frame_times(demos.episodes[0].states, args.size, args.rounds, args.frames)
    base = {r["camera"]: r for r in frames if r["config"] == "robosuite defaults"}
    for r in frames:
        r["speedup_median"] = base[r["camera"]]["ms_median"] / r["ms_median"]
        r["speedup_min"] = base[r["camera"]]["ms_min"] / r["ms_min"]
    emit(f"## Frame render time at {args.size}x{args.size}, per camera\n")
    cols = ["config", "camera", "ms_median", "ms_min", "speedup_median", "speedup_min"]
    emit(table(frames, [*cols, "pixels_changed_vs_robosuite"]))

    steps = step_times(args.size, args.steps)
    emit(f"\n## One control step of lift with both cameras at {args.size}x{args.size}\n")
    emit(table(steps, ["setup", "ms_per_step_median", "ms_per_step_min"]))

    with tempfile.TemporaryDirectory() as d:
        rows, store = throughput(args.demos, args.size, Path(d))
    one = rows[0]["states_per_s"]
    for r in rows:
        r["speedup_vs_1_process"] = r["states_per_s"] / one
    emit(f"\n## Rendering a state-only file from its states ({args.size}x{args.size}, both cameras)\n")
    cols = ["setup", "workers", "demos", "states", "wall_s", "states_per_s", "frames_per_s"]
    emit(table(rows, [*cols, "speedup_vs_1_process"]))
    emit("\n## Stored frames\n")
    emit(table(store, ["storage", "bytes_per_frame", "ratio_vs_raw", "read_ms_per_frame", "bytes"]))

    result = {
        "meta": {
            "cpu_model": cpu_model(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "mujoco_gl": os.environ.get("MUJOCO_GL"),
            "image_size": args.size,
            "rounds": args.rounds,
            "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(),
            "wall_s": time.perf_counter() - t_start,
            "note": "medians over interleaved rounds; load average shows how busy the machine was",
        },
        "frame_render": frames,
        "step": steps,
        "render_from_states": rows,
        "storage": store,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    meta = result["meta"]
    head = (
        f"# benchmarks/render.py\n\n{meta['cpu_model']}, {meta['cpus']} cores, load average "
        f"{meta['loadavg_before'][0]:.1f} before and {meta['loadavg_after'][0]:.1f} after (other jobs share the "
        "machine: compare rows of one run, not runs).\n\n"
    )
    args.out.with_suffix(".md").write_text(head + "\n".join(MD) + "\n")
    print(f"\nwrote {args.out} ({result['meta']['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
