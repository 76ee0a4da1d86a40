"""How does an image policy fail? Classifies each episode of a registered task's rollouts from the
simulator's state (issue 15): no video to watch, numbers per episode.

    .venv/bin/python benchmarks/vision_failures.py [--data-dir paper-work/vision_lift] [--task lift]
        [--episodes 50] [--eval-seed 100000] [--out benchmarks/results/vision_failures.json]

The policy (vision_lift.py's registry in --data-dir) runs in this process through the evaluator,
wrapped so that every policy call also records the object's and the gripper site's positions and the
chunk's gripper command from the env's full observation (which the policy itself does not see). Per
episode it reports:

- `min_xy_cm`: the closest the site came to the object horizontally while within 3 cm of its height;
- `close_xy_cm`, `close_dz_cm`: where the site was, relative to the object, at the first policy call
  whose chunk commands the gripper shut (its first action > 0), and `close_step`;
- `lift_cm`: the object's highest rise above its start;
- `outcome`: success; `no_close` (never commanded shut); `missed` (shut with the object not between
  the fingers: it never rose 1 cm); `dropped` (it rose at least 1 cm, then not to success); `slow`
  (it was rising when the step cap came).

Over the episodes, `close_follows_object_slope` fits where the gripper first closed against where the
object lay, per axis: 1 follows the object, 0 is a blind policy.

Prints the outcome counts and every episode's row, and writes the JSON.

Measured (session 17, lift from cameras, 200 demos, 3000 steps, episodes 0-19 of seed 100000):
trained on random 76-of-84 crops, 4/20, 16 grasps closed beside the cube (2.75 cm from it on
average), slopes 0.13 and 0.19; on the centre window, 20/20, 0.35 cm, slopes 0.94 and 0.94.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from sdp.bundle import TaskPolicy  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.sim.evaluate import evaluate  # noqa: E402
from service.registry import Registry  # noqa: E402

OBJECT_KEY = {"lift": "cube_pos", "can": "Can_pos"}


class Recorder:
    """A TaskPolicy that also logs, per call, the object's and site's positions and the gripper command."""

    def __init__(self, policy: TaskPolicy, object_key: str):
        self.policy = policy
        self.key = object_key
        self.episodes: list[list[dict[str, Any]]] = []
        self.cameras = policy.cameras
        self.n_obs_steps = policy.n_obs_steps

    def reset(self, seed: int | None = None) -> None:
        self.episodes.append([])
        self.policy.reset(seed=seed)

    def __call__(self, frames: dict[str, np.ndarray]) -> np.ndarray:
        chunk = np.asarray(self.policy(frames))
        self.episodes[-1].append(
            {
                "obj": np.asarray(frames[self.key][-1], dtype=float),
                "eef": np.asarray(frames["robot0_eef_pos"][-1], dtype=float),
                "grip": float(chunk[0, -1]),
            }
        )
        return chunk


def classify(calls: list[dict[str, Any]], success: bool, steps: int, max_steps: int) -> dict[str, Any]:
    obj = np.stack([c["obj"] for c in calls])
    eef = np.stack([c["eef"] for c in calls])
    rel = eef - obj
    xy = np.linalg.norm(rel[:, :2], axis=1)
    low = np.abs(rel[:, 2]) < 0.03
    shut = [i for i, c in enumerate(calls) if c["grip"] > 0]
    lift = float(obj[:, 2].max() - obj[0, 2])
    row: dict[str, Any] = {
        "success": success,
        "steps": steps,
        "min_xy_cm": round(100 * float(xy[low].min()), 2) if low.any() else None,
        "lift_cm": round(100 * lift, 2),
        "close_call": shut[0] if shut else None,
        "object_xy_cm": [round(100 * float(v), 2) for v in obj[0, :2]],
    }
    if shut:
        i = shut[0]
        row.update(
            close_xy_cm=round(100 * float(xy[i]), 2),
            close_dz_cm=round(100 * float(rel[i, 2]), 2),
            close_eef_xy_cm=[round(100 * float(v), 2) for v in eef[i, :2]],
        )
    if success:
        row["outcome"] = "success"
    elif not shut:
        row["outcome"] = "no_close"
    elif lift < 0.01:
        row["outcome"] = "missed"
    elif steps >= max_steps and obj[-1, 2] - obj[0, 2] > 0.01:
        row["outcome"] = "slow"
    else:
        row["outcome"] = "dropped"
    return row


def follow_slopes(rows: list[dict[str, Any]]) -> list[float] | None:
    """Per axis (x, y), the least-squares slope of where the gripper first closed against where the
    object lay: 1 follows the object, 0 goes to the same place wherever it is (a blind policy)."""
    pts = [(r["object_xy_cm"], r["close_eef_xy_cm"]) for r in rows if "close_eef_xy_cm" in r]
    if len(pts) < 3:
        return None
    obj, eef = np.array([p[0] for p in pts]), np.array([p[1] for p in pts])
    return [round(float(np.polyfit(obj[:, j], eef[:, j], 1)[0]), 3) for j in range(2)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-dir", type=Path, default=ROOT / "paper-work" / "vision_lift")
    ap.add_argument("--task", default="lift", choices=sorted(OBJECT_KEY))
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--eval-seed", type=int, default=100_000)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "vision_failures.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    service = args.data_dir / "service"
    reg = Registry.from_url(f"sqlite:///{service / 'registry.db'}", service / "blobs")
    policy, version = reg.task_policy(args.task)
    reg.dispose()
    rec = Recorder(TaskPolicy(policy, args.task), OBJECT_KEY[args.task])
    t0 = time.perf_counter()
    res = evaluate(rec, task=args.task, episodes=args.episodes, seed=args.eval_seed, trace_episode=None)
    rows = [
        {"episode": e.index, **classify(calls, e.success, e.steps, res.max_steps)}
        for e, calls in zip(res.episodes, rec.episodes)
    ]
    counts = dict(Counter(r["outcome"] for r in rows))
    print(f"\n{args.task} v{version}: {res.successes}/{res.n_episodes} ({time.perf_counter() - t0:.0f} s)")
    print("outcomes:", ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    cols = (
        "episode",
        "outcome",
        "steps",
        "object_xy_cm",
        "min_xy_cm",
        "close_call",
        "close_eef_xy_cm",
        "close_xy_cm",
        "close_dz_cm",
        "lift_cm",
    )
    print("\n| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r.get(c, "")) for c in cols) + " |")
    slopes = follow_slopes(rows)
    print(f"\nclosing point against the object's position, slope per axis (1: follows it): {slopes}")
    ok = [r for r in rows if r["success"] and "close_xy_cm" in r]
    if ok:
        print(f"\nsuccesses' mean close_xy_cm: {np.mean([r['close_xy_cm'] for r in ok]):.2f}")
    out = {
        "task": args.task,
        "version": version,
        "data_dir": str(args.data_dir),
        "eval_seed": args.eval_seed,
        "success_rate": res.success_rate,
        "outcomes": counts,
        "close_follows_object_slope": slopes,
        "episodes": rows,
        "cpu": f"{cpu_model()} ({os.cpu_count()} cores)",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
