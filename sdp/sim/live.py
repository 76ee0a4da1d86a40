"""Evaluate a task of an in-memory policy, e.g. in the middle of training with its EMA weights in.

The task's bundle (only the experts its router can select) is written to a temporary file, and
every rollout process loads it, so the rollouts use exactly the weights of the moment of the call
while training goes on with its own copy.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

from sdp import artifacts as A
from sdp.bundle import load_bundle, write_bundle
from sdp.policy import SparseDiffusionPolicy
from sdp.sim.evaluate import EvalResult, ProgressFn, evaluate


def evaluate_live(
    policy: SparseDiffusionPolicy,
    task: str,
    *,
    env: str,
    episodes: int,
    seed: int = 0,
    workers: int = 1,
    max_steps: int | None = None,
    progress: ProgressFn | None = None,
) -> EvalResult:
    """`episodes` rollouts of `task` in robosuite env `env` (a task name or env name), seeds
    episode_seed(seed, i) as in sdp.sim.evaluate, across `workers` processes (this one included)."""
    with tempfile.TemporaryDirectory(prefix="sdp-live-") as d:
        path = Path(d) / "policy.sdpb"
        task_arts = A.export_task(policy, task)
        needed = A.task_expert_ids(task_arts)
        write_bundle(path, policy.cfg, A.export_trunk(policy), A.export_experts(policy, needed), task_arts)
        return evaluate(
            policy_factory=functools.partial(load_bundle, str(path)),
            task=env,
            episodes=episodes,
            max_steps=max_steps,
            seed=seed,
            workers=workers,
            trace_episode=None,
            progress=progress,
        )
