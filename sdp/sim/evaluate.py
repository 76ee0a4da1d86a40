"""Closed-loop evaluation of a policy in robosuite, optionally over several processes.

A policy is any callable with the `Policy` protocol below. The evaluator keeps the last To frames of
every observation key (at an episode's start the first frame is repeated To times, as Diffusion
Policy does), asks the policy for an action chunk, executes all Ta actions of it, then asks again.
An episode ends at the first step where the task succeeds, or after `max_steps` steps.

Episode i is seeded `episode_seed(seed, i)` in an env built with construction seed `seed` (see
`sdp.sim.envs`), so results are the same whichever process runs which episode: a deterministic
policy gives identical results with workers=1 and workers=4.
"""

from __future__ import annotations

import base64
import contextlib
import inspect
import logging
import multiprocessing as mp
import os
import queue
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sdp.data.types import is_image_key
from sdp.seeding import episode_seed
from sdp.sim.cameras import RenderOptions, draw, offscreen_context
from sdp.sim.envs import SimEnv, make_env, sim_task
from sdp.sim.stats import wilson_interval

log = logging.getLogger(__name__)


@runtime_checkable
class Policy(Protocol):
    """What the evaluator drives. Only `__call__` is required.

    - `__call__(obs_history) -> actions`: `obs_history` maps every observation key to a float32 array
      (To, D), oldest frame first; it returns an action chunk (Ta, Da) (a single action (Da,) is
      taken as Ta=1). All Ta actions are executed before the next call.
    - `reset()` (optional): called at the start of every episode. If it accepts a `seed` argument the
      evaluator passes the episode's seed, so that a stochastic policy can be made deterministic per
      episode however episodes are spread over processes.
    - `n_obs_steps` (optional attribute, default 2): To, how many frames of history to keep.
    - `cameras` (optional attribute, sdp.sim.cameras.Cameras or None): cameras to render; their
      frames join the history as `<camera>_image`, uint8 (To, H, W, 3).
    - `trace(obs_history) -> dict` (optional): called right after each policy call in episode
      `trace_episode`; its JSON-able results are stored with the env step index (e.g. router scores
      per expert, which the dashboard plots). A policy with cameras also gets the newest frame of its
      first camera stored with each point (`frame`: base64 PNG, `camera`: its key; see trace_frame).
    """

    def __call__(self, obs_history: dict[str, np.ndarray]) -> np.ndarray: ...


@dataclass
class EpisodeResult:
    index: int  # episode number within the evaluation
    seed: int  # the env seed of this episode: episode_seed(seed, index)
    success: bool
    steps: int  # env steps taken (stops at the first success)
    wall_time: float  # seconds
    render_time: float = 0.0  # of which rendering the policy's cameras (0: it observes none)


@dataclass
class EvalResult:
    task: str
    episodes: list[EpisodeResult]
    seed: int
    max_steps: int
    workers: int
    wall_time: float  # seconds for the whole evaluation, process start-up included
    trace: list[dict[str, Any]] | None = None  # [{"step": t, **policy.trace(...)}, ...] of trace_episode
    # (with cameras, also "frame" and "camera": see trace_frame)
    video: str | None = None  # path of the recorded video (file, or folder of PNGs)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    @property
    def success_rate(self) -> float:
        return self.successes / self.n_episodes if self.episodes else 0.0

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.n_episodes)

    @property
    def mean_steps(self) -> float:
        return float(np.mean([e.steps for e in self.episodes])) if self.episodes else 0.0

    def to_dict(self) -> dict[str, Any]:
        low, high = self.ci95
        return {
            "task": self.task,
            "n_episodes": self.n_episodes,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "ci95": [low, high],
            "mean_steps": self.mean_steps,
            "seed": self.seed,
            "max_steps": self.max_steps,
            "workers": self.workers,
            "wall_time": self.wall_time,
            "episodes": [asdict(e) for e in self.episodes],
            "trace": self.trace,
            "video": self.video,
            **self.extra,
        }


ProgressFn = Callable[[int, int, int], None]  # (done episodes, total, successes so far)


def evaluate(
    policy: Policy | None = None,
    *,
    policy_factory: Callable[[], Policy] | None = None,
    task: str,
    episodes: int,
    max_steps: int | None = None,
    seed: int = 0,
    workers: int = 1,
    trace_episode: int | None = 0,
    video_path: str | os.PathLike[str] | None = None,
    video_episode: int | None = None,
    progress: ProgressFn | None = None,
) -> EvalResult:
    """Roll a policy out for `episodes` episodes of `task` and report per-episode and overall success.

    `workers` is the number of processes rolling out, this one included. This process uses `policy`
    (or `policy_factory()`); with workers>1, each of the workers-1 spawned processes builds its own
    from `policy_factory`, a picklable zero-arg callable (e.g. a module-level function or a
    functools.partial of one), with torch (if it imports it) limited to one thread. `video_path` records
    episode `video_episode` (default: `trace_episode`, else 0) as mp4, or PNG frames if no mp4
    writer works; it needs an offscreen GL context (MUJOCO_GL=egl).
    """
    spec = sim_task(task)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if (policy is None) == (policy_factory is None):
        raise ValueError("give exactly one of policy and policy_factory")
    if workers > 1 and policy_factory is None:
        raise ValueError("workers > 1 needs policy_factory (each process builds its own policy)")
    max_steps = int(max_steps or spec.max_steps)
    if video_episode is None:
        video_episode = trace_episode if trace_episode is not None else 0
    video = str(video_path) if video_path else None
    job = _Job(spec.name, seed, max_steps, trace_episode, video, video_episode)

    t0 = time.perf_counter()
    results: list[_Outcome] = []
    n_success = 0

    def collect(outcome: _Outcome) -> None:
        nonlocal n_success
        results.append(outcome)
        n_success += outcome[0].success
        if progress:
            progress(len(results), episodes, n_success)

    workers = min(workers, episodes)
    if workers == 1:
        runner = _Runner(job, policy if policy is not None else policy_factory())  # type: ignore[misc]
        for i in range(episodes):
            collect(runner.run(i))
    else:
        _run_parallel(job, policy, policy_factory, episodes, workers, collect)  # type: ignore[arg-type]
    results.sort(key=lambda r: r[0].index)
    trace = next((r[1] for r in results if r[1] is not None), None)
    video = next((r[2] for r in results if r[2] is not None), None)
    return EvalResult(
        task=spec.name,
        episodes=[r[0] for r in results],
        seed=seed,
        max_steps=max_steps,
        workers=workers,
        wall_time=time.perf_counter() - t0,
        trace=trace,
        video=video,
    )


@dataclass(frozen=True)
class _Job:
    task: str
    seed: int
    max_steps: int
    trace_episode: int | None
    video_path: str | None
    video_episode: int


class _Runner:
    """One env and one policy; runs episodes by index."""

    def __init__(self, job: _Job, policy: Policy):
        self.job = job
        self.policy = policy
        # a policy that observes cameras names them (sdp.bundle.TaskPolicy.cameras): they are rendered
        self.env: SimEnv = make_env(job.task, job.seed, cameras=getattr(policy, "cameras", None))
        self.n_obs = int(getattr(policy, "n_obs_steps", 2) or 1)
        reset = getattr(policy, "reset", None)
        self._reset = reset if callable(reset) else None
        self._reset_takes_seed = self._reset is not None and _accepts(self._reset, "seed")
        trace = getattr(policy, "trace", None)
        self._trace = trace if callable(trace) else None
        cams = getattr(policy, "cameras", None)
        self._trace_camera = cams.keys[0] if cams is not None else None  # its frame joins the trace

    def run(self, index: int) -> tuple[EpisodeResult, list[dict[str, Any]] | None, str | None]:
        job, env = self.job, self.env
        t0, render0 = time.perf_counter(), env.render_s
        ep_seed = episode_seed(job.seed, index)
        obs = env.reset(ep_seed)
        if self._reset_takes_seed:
            self._reset(seed=ep_seed)  # type: ignore[misc]
        elif self._reset is not None:
            self._reset()
        history = {k: deque([_frame(k, v)] * self.n_obs, maxlen=self.n_obs) for k, v in obs.items()}
        tracing = self._trace is not None and index == job.trace_episode
        trace: list[dict[str, Any]] | None = [] if tracing else None
        recording = job.video_path is not None and index == job.video_episode
        recorder = _VideoRecorder(env, job.video_path) if recording else None  # type: ignore[arg-type]
        steps, success = 0, False
        while steps < job.max_steps and not success:
            frames = {k: np.stack(v) for k, v in history.items()}  # key -> (To, D)
            chunk = np.asarray(self.policy(frames), dtype=np.float64)
            if chunk.ndim == 1:
                chunk = chunk[None]
            if chunk.ndim != 2 or chunk.shape[1] != env.action_dim or chunk.shape[0] == 0:
                expected = f"(Ta, {env.action_dim})"
                raise ValueError(f"policy returned actions of shape {chunk.shape}, expected {expected}")
            if trace is not None:
                point = {"step": steps, **_jsonable(self._trace(frames))}  # type: ignore[misc]
                if self._trace_camera in frames:  # what the policy saw last, for the dashboard
                    point.update(frame=trace_frame(frames[self._trace_camera][-1]), camera=self._trace_camera)
                trace.append(point)
            for action in chunk:
                obs, _, success = env.step(action)
                steps += 1
                for k, v in obs.items():
                    history[k].append(_frame(k, v))
                if recorder:
                    recorder.capture()
                if success or steps >= job.max_steps:
                    break
        if trace:
            thin_frames(trace)
        video = recorder.close() if recorder else None
        wall = time.perf_counter() - t0
        result = EpisodeResult(index, ep_seed, bool(success), steps, wall, env.render_s - render0)
        return result, trace, video


def _f32(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=np.float32).reshape(-1)


def _frame(key: str, v: np.ndarray) -> np.ndarray:
    """One observation for the history: camera frames stay uint8 (H, W, 3), the rest float32 (D,)."""
    return np.asarray(v, dtype=np.uint8) if is_image_key(key) else _f32(v)


def _jsonable(x: Any) -> Any:
    """numpy arrays and scalars inside dicts/lists -> plain Python, so traces serialize as JSON."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray | np.generic):
        return x.tolist()
    return x


TRACE_FRAME_SIDE = 96  # a trace's frames are at most this many pixels a side (larger ones shrink)
TRACE_FRAMES_CHARS = 1_000_000  # base64 characters of one trace's frames in all (see thin_frames)


def trace_frame(frame: np.ndarray) -> str:
    """A camera frame (H, W, 3) uint8 as base64 PNG for a trace, shrunk by a whole factor (area
    averaging) until neither side exceeds TRACE_FRAME_SIDE. An 84x84 agentview frame of Lift is some
    8 kB of base64: a 400-step episode in chunks of 8 keeps about 400 kB."""
    import cv2

    h, w = frame.shape[:2]
    factor = -(-max(h, w) // TRACE_FRAME_SIDE)  # ceil
    if factor > 1:
        frame = cv2.resize(frame, (max(w // factor, 1), max(h // factor, 1)), interpolation=cv2.INTER_AREA)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(frame[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise ValueError(f"could not encode a frame of shape {frame.shape} as PNG")
    return base64.b64encode(png.tobytes()).decode("ascii")


def thin_frames(trace: list[dict[str, Any]], budget: int = TRACE_FRAMES_CHARS) -> None:
    """Bound a trace's frames to `budget` base64 characters: while they exceed it, every other
    point still holding a frame loses it (the first keeps its own), so a long episode keeps frames
    spread evenly over it. Points keep their scores either way."""
    while True:
        held = [p for p in trace if "frame" in p]
        if len(held) <= 1 or sum(len(p["frame"]) for p in held) <= budget:
            return
        for p in held[1::2]:
            del p["frame"], p["camera"]


def _accepts(fn: Callable[..., Any], name: str) -> bool:
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


# -- worker processes --------------------------------------------------------------------------------

_Outcome = tuple[EpisodeResult, list[dict[str, Any]] | None, str | None]


def _run_parallel(
    job: _Job,
    policy: Policy | None,
    factory: Callable[[], Policy],
    episodes: int,
    workers: int,
    collect: Callable[[_Outcome], None],
) -> None:
    """Run episodes in `workers` processes in all: this one plus workers-1 spawned ones.

    Every process claims the next episode index from a shared counter, so the work balances itself
    and this process starts rolling out while the others are still importing robosuite.
    """
    ctx = mp.get_context("spawn")
    counter = ctx.Value("i", 0)  # the next unclaimed episode index
    out = ctx.Queue()
    with _single_threaded_children():
        procs = [
            ctx.Process(target=_worker_main, args=(job, factory, counter, episodes, out), daemon=True)
            for _ in range(workers - 1)
        ]
        for proc in procs:
            proc.start()
    done = 0

    def drain(block: bool) -> None:
        nonlocal done
        while done < episodes:
            try:
                msg = out.get(timeout=1.0) if block else out.get_nowait()
            except queue.Empty:
                if not block:
                    return
                if not any(p.is_alive() for p in procs) and out.empty():
                    raise RuntimeError(
                        "an evaluation worker process died before finishing its episode"
                    ) from None
                continue
            if msg[0] == "error":
                raise RuntimeError(f"episode {msg[1]} failed in a worker process:\n{msg[2]}")
            collect(msg[1])
            done += 1

    try:
        runner = _Runner(job, policy if policy is not None else factory())
        while (index := _claim(counter, episodes)) is not None:
            collect(runner.run(index))
            done += 1
            drain(block=False)
        drain(block=True)
    finally:
        for proc in procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()


def _claim(counter: Any, episodes: int) -> int | None:
    with counter.get_lock():
        index = int(counter.value)
        if index >= episodes:
            return None
        counter.value = index + 1
    return index


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Children inherit the environment when they start: one BLAS/OpenMP thread each."""
    saved = {v: os.environ.get(v) for v in THREAD_VARS}
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _worker_main(job: _Job, factory: Callable[[], Policy], counter: Any, episodes: int, out: Any) -> None:
    index = -1
    try:
        policy = factory()
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
        runner = _Runner(job, policy)
        while (index := _claim(counter, episodes)) is not None:
            out.put(("ok", runner.run(index)))
    except BaseException:
        out.put(("error", index, traceback.format_exc()))


# -- video -------------------------------------------------------------------------------------------


class _VideoRecorder:
    """Renders each step offscreen; writes mp4 (OpenCV) or PNG frames.

    It draws as the policy's cameras are drawn (sdp.sim.cameras: visual meshes only, sdp's render
    options, a buffer of the video's size) through a GL context of its own, made current at every
    frame, for one episode only. The sim's own context (the policy's cameras) stays in place, so a
    recorded episode sees the frames an unrecorded one sees; rendering only reads the simulation.
    """

    def __init__(self, env: SimEnv, path: str, camera: str = "frontview", size: tuple[int, int] = (256, 256)):
        self.path = Path(path)
        self.frames: list[np.ndarray] = []
        self.camera = camera
        self.size = size
        self.options = RenderOptions()
        self.ctx: Any = None
        sim = env.env.sim
        own = sim._render_context_offscreen
        try:
            self.ctx = offscreen_context(env.env, sim, self.options, *size)
            self.capture()
        except Exception as exc:  # no GL context: the evaluation goes on without video
            log.warning("video disabled: cannot render offscreen (%s)", exc)
            self.ctx = None
        finally:
            sim._render_context_offscreen = own  # robosuite made ours the sim's: put its own back

    def capture(self) -> None:
        if self.ctx is not None:
            w, h = self.size
            self.frames.append(draw(self.ctx, self.camera, w, h, self.options))  # (H, W, 3) upright

    def close(self) -> str | None:
        self.ctx = None  # frees the GL context
        if not self.frames:
            return None
        return write_video(self.frames, self.path)


def write_video(frames: list[np.ndarray], path: Path, fps: int = 20) -> str:
    """Write RGB frames (H, W, 3) as an mp4 at `path`; if that fails, as PNGs in a folder `path`."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    if path.suffix.lower() == ".mp4":
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if writer.isOpened():
            for f in frames:
                writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
            writer.release()
            if path.exists() and path.stat().st_size > 0:
                return str(path)
        log.warning("mp4 writing failed; writing PNG frames instead")
    folder = path.with_suffix("") if path.suffix else path
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"frame_{i:04d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    return str(folder)


__all__ = ["EpisodeResult", "EvalResult", "Policy", "evaluate", "wilson_interval", "write_video"]
