"""Evaluations: a simulation evaluation of one router version, stored with it (idempotent by job)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select

from service.models import Evaluation, RouterVersion
from service.registry.base import RegistryBase
from service.registry.types import NotFound, json_safe


class EvaluationsMixin(RegistryBase):
    def add_evaluation(self, job_id: str, task: str, version: int, result: dict[str, Any]) -> dict[str, Any]:
        """Store an evaluation (sdp.sim.evaluate.EvalResult.to_dict()-shaped: success_rate, ci95 or ci,
        episodes, trace). Idempotent by job id. Returns the stored evaluation."""
        from service.registry.views import evaluation_view

        result = json_safe(result)
        episodes = result.get("episodes") or []
        n = int(result.get("n_episodes", len(episodes) if isinstance(episodes, list) else episodes))
        ci = result.get("ci95", result.get("ci")) or [0.0, 1.0]
        summary = {k: v for k, v in result.items() if k not in ("episodes", "trace")}

        def insert() -> dict[str, Any]:
            with self._write() as s:
                got = s.scalar(select(Evaluation).where(Evaluation.job_id == job_id))
                if got is None:
                    if s.get(RouterVersion, (task, version)) is None:
                        raise NotFound(f"task {task!r} has no version {version}", field="version")
                    got = Evaluation(
                        job_id=job_id,
                        task=task,
                        version=version,
                        episodes=n,
                        success_rate=float(result.get("success_rate") or 0.0),
                        ci_low=float(ci[0]),
                        ci_high=float(ci[1]),
                        results=episodes if isinstance(episodes, list) else [],
                        trace=result.get("trace"),
                        summary=summary,
                    )
                    s.add(got)
                    s.flush()
                return evaluation_view(got)

        return self._retry(insert, lambda: None)
