"""Success curves: a learn job's evaluation points during training (`eval_every`), stored as they
are measured. Idempotent by (job, step): a redelivered job that measures a point again keeps the
first measurement."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select

from service.models import CurvePoint
from service.registry.base import RegistryBase


def point_view(p: CurvePoint) -> dict[str, Any]:
    return {
        "step": p.step,
        "total_steps": p.total_steps,
        "success_rate": p.success_rate,
        "episodes": p.episodes,
        "ci95": [p.ci_low, p.ci_high],
        "seed": p.seed,
        "wall_s": p.wall_s,
    }


class CurvesMixin(RegistryBase):
    def add_curve_point(
        self, job_id: str, task: str, step: int, total_steps: int, result: dict[str, Any], seed: int
    ) -> dict[str, Any]:
        """Store one point (`result`: success_rate, ci95, n_episodes, wall_time, as
        sdp.sim.evaluate.EvalResult.to_dict() gives them). Returns the stored point."""

        def insert() -> dict[str, Any]:
            with self._write() as s:
                got = s.scalar(select(CurvePoint).where(CurvePoint.job_id == job_id, CurvePoint.step == step))
                if got is None:
                    ci = result.get("ci95") or (0.0, 1.0)
                    got = CurvePoint(
                        job_id=job_id,
                        task=task,
                        step=int(step),
                        total_steps=int(total_steps),
                        episodes=int(result["n_episodes"]),
                        success_rate=float(result["success_rate"]),
                        ci_low=float(ci[0]),
                        ci_high=float(ci[1]),
                        seed=int(seed),
                        wall_s=float(result.get("wall_time") or 0.0),
                    )
                    s.add(got)
                    s.flush()
                return point_view(got)

        return self._retry(insert, lambda: None)

    def curve(self, job_id: str) -> list[dict[str, Any]]:
        """A job's points, in step order."""
        with self._read() as s:
            rows = s.scalars(select(CurvePoint).where(CurvePoint.job_id == job_id).order_by(CurvePoint.step))
            return [point_view(p) for p in rows]
