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


def train_stage(
    policy: SparseDiffusionPolicy, stage: str, demos: dict[str, DemoSet], steps: int
) -> dict[str, Any]:
    res = run_stage(policy, stage, demos, TrainConfig(steps=steps))
    name = next(iter(demos))
    return {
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
