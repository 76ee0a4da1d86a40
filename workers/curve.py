"""A learn job's success curve (`eval_every`): the task being trained, evaluated in simulation at
step 0, every `eval_every` steps and at the end, on the same seeds at every point.

The rollouts run between optimizer steps with the EMA weights swapped in (sdp.train's checkpoint
hook), so training is slowed by exactly their own time, which the reported throughput leaves out.
Each point is stored as it is measured (Registry.add_curve_point) and shown in the job's progress.
"""

from __future__ import annotations

from typing import Any

from sdp.policy import SparseDiffusionPolicy
from sdp.sim.envs import sim_task
from sdp.sim.live import evaluate_live
from workers.children import children_allowed
from workers.runtime import Monitor, Runtime

DEFAULT_CURVE_EPISODES = 10


class CurveRecorder:
    def __init__(
        self,
        rt: Runtime,
        job_id: str,
        monitor: Monitor,
        task: str,
        env: str | None,
        every: int,
        episodes: int | None,
        total_steps: int,
        seed: int = 0,
        max_steps: int | None = None,
    ):
        self.rt, self.job_id, self.monitor, self.task = rt, job_id, monitor, task
        self.every, self.seed, self.max_steps = every, seed, max_steps
        self.episodes = int(episodes or DEFAULT_CURVE_EPISODES)
        self.env = sim_task(env or task).name  # fails before training when the env is unknown
        self.total_steps = total_steps  # planned; the end point's step once training ended
        self.points: list[dict[str, Any]] = []

    def hook(self, step: int, policy: SparseDiffusionPolicy) -> None:
        """sdp.train checkpoint hook: evaluate at the multiples of `every` (validation points that
        fall between them are skipped)."""
        if step % self.every == 0 and not any(p["step"] == step for p in self.points):
            self.measure(step, policy)

    def finish(self, steps: int, policy: SparseDiffusionPolicy) -> list[dict[str, Any]]:
        """The end point, if the last multiple of `every` was not the end: the weights that will be
        registered. Returns the curve."""
        self.total_steps = steps
        if not any(p["step"] == steps for p in self.points):
            self.measure(steps, policy)
        return self.points

    def measure(self, step: int, policy: SparseDiffusionPolicy) -> None:
        mon = self.monitor
        mon.write(
            {"phase": "evaluating", "curve_step": step, "episodes_done": 0, "total_episodes": self.episodes}
        )

        def progress(done: int, total: int, successes: int) -> None:
            mon.write(
                {"phase": "evaluating", "curve_step": step, "episodes_done": done, "successes": successes}
            )
            if mon.should_cancel():
                from sdp.train import Cancelled

                raise Cancelled(f"cancelled while evaluating step {step} ({done} of {total} episodes)")

        workers = min(self.rt.ws.eval_workers, self.episodes)
        with children_allowed():
            res = evaluate_live(
                policy,
                self.task,
                env=self.env,
                episodes=self.episodes,
                seed=self.seed,
                workers=workers,
                max_steps=self.max_steps,
                progress=progress,
            )
        total = max(self.total_steps, step)
        point = self.rt.retry(
            lambda: self.rt.registry.add_curve_point(
                self.job_id, self.task, step, total, res.to_dict(), self.seed
            ),
            "storing a curve point",
        )
        self.points.append(point)
        mon.write({"phase": "training", "curve": self.points})
