"""Baselines run in-library (FFT chain, TCD multitask): the same sdp.pipeline and evaluator as the
service's jobs, but on policies the registry cannot hold (FFT rewrites old experts; TCD has none)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from benchmarks.tables import snapshot
from sdp.bundle import TaskPolicy
from sdp.config import TrainConfig
from sdp.data.types import DemoSet
from sdp.pipeline import run_stage
from sdp.policy import SparseDiffusionPolicy
from sdp.sim.evaluate import evaluate
from sdp.sim.live import evaluate_live


def train_stage(
    policy: SparseDiffusionPolicy,
    stage: str,
    demos: dict[str, DemoSet],
    steps: int,
    curve: dict[str, Any] | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """One in-library stage. With `curve` ({"every", "episodes", "max_steps", "seed"}), the (first)
    task is evaluated at step 0, every `every` steps and at the end, as a learn job's eval_every."""
    name = next(iter(demos))
    points: list[dict[str, Any]] = []

    def hook(step: int, pol: SparseDiffusionPolicy) -> None:
        assert curve is not None
        if step % curve["every"] and step != steps:
            return
        r = evaluate_live(
            pol,
            name,
            env=name,
            episodes=curve["episodes"],
            seed=curve["seed"],
            workers=min(workers, curve["episodes"]),
            max_steps=curve["max_steps"],
        )
        points.append(
            {"step": step, "success_rate": r.success_rate, "episodes": r.n_episodes, "ci95": list(r.ci95)}
        )

    res = run_stage(
        policy,
        stage,
        demos,
        TrainConfig(steps=steps),
        on_checkpoint=hook if curve else None,
        checkpoint_every=curve["every"] if curve else 0,
    )
    return {
        "curve": points,
        "steps": res.train.steps,
        "train_wall_s": round(res.train.wall_s, 1),
        "samples_per_s": round(res.train.samples_per_s, 1),
        "final_loss": res.train.final_loss,
        "val_loss": res.train.val_loss,
        "params": {t: policy.param_counts(t) for t in policy.tasks},
        "task": name,
    }


def _task_policy(folder: str, task: str, seed: int) -> TaskPolicy:
    return TaskPolicy(snapshot.load(Path(folder)), task, seed)


def evaluate_saved(
    folder: Path, task: str, episodes: int, seed: int, max_steps: int | None, workers: int
) -> dict:
    """Evaluate a task of a saved policy in `workers` processes (each loads the snapshot)."""
    factory = functools.partial(_task_policy, str(folder), task, 0)
    res = evaluate(
        policy_factory=factory, task=task, episodes=episodes, max_steps=max_steps, seed=seed, workers=workers
    )
    d = res.to_dict()
    keep = ("task", "success_rate", "ci95", "n_episodes", "successes", "mean_steps", "seed", "wall_time")
    return {k: d[k] for k in keep} | {"episode_success": [bool(e["success"]) for e in d["episodes"]]}
