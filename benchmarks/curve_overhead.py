"""What a success curve (a learn job's `eval_every`) costs training: the same stage trained twice in
one process, without and with the curve, and the difference in wall time set against the curve's own
rollout time. The goal (issue 14): the curve slows training by no more than its rollouts take.

    python benchmarks/curve_overhead.py                      # lift, 300 steps, a point every 100
    python benchmarks/curve_overhead.py --steps 600 --every 200 --episodes 4

Prints a table and writes benchmarks/results/curve_overhead.json.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from sdp.config import ModelConfig, TrainConfig  # noqa: E402
from sdp.pipeline import run_stage  # noqa: E402
from sdp.policy import SparseDiffusionPolicy  # noqa: E402
from sdp.sim.live import evaluate_live  # noqa: E402
from sdp.sim.scripted import collect_demos  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="lift")
    ap.add_argument("--demos", type=int, default=10)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=80, help="episode step cap of the curve's rollouts")
    ap.add_argument("--workers", type=int, default=1, help="rollout processes per point")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    demos, _ = collect_demos(a.task, a.demos, seed=0, noise=0.05, jitter=0.5)
    cfg = TrainConfig(steps=a.steps)

    def stage(curve: bool) -> dict[str, float]:
        torch.manual_seed(0)
        policy = SparseDiffusionPolicy(ModelConfig())
        rollouts: list[float] = []

        def hook(step: int, pol: SparseDiffusionPolicy) -> None:
            if step % a.every and step != a.steps:
                return
            t0 = time.perf_counter()
            evaluate_live(
                pol, a.task, env=a.task, episodes=a.episodes, workers=a.workers, max_steps=a.max_steps
            )
            rollouts.append(time.perf_counter() - t0)

        t0 = time.perf_counter()
        res = run_stage(
            policy,
            "base",
            {a.task: demos},
            cfg,
            on_checkpoint=hook if curve else None,
            checkpoint_every=a.every if curve else 0,
        )
        return {
            "wall_s": time.perf_counter() - t0,
            "train_wall_s": res.train.wall_s,
            "rollout_s": sum(rollouts),
            "points": len(rollouts),
        }

    plain, curved = stage(False), stage(True)
    extra = curved["wall_s"] - plain["wall_s"]
    ratio = extra / curved["rollout_s"] if curved["rollout_s"] else float("nan")
    rows = [
        ("without curve", plain),
        ("with curve", curved),
    ]
    print(f"| {a.task}, {a.steps} steps | wall | training | rollouts | points |")
    print("|---|---|---|---|---|")
    for name, r in rows:
        print(
            f"| {name} | {r['wall_s']:.1f} s | {r['train_wall_s']:.1f} s | {r['rollout_s']:.1f} s | {r['points']} |"
        )
    print(
        f"\nextra wall {extra:.1f} s for {curved['rollout_s']:.1f} s of rollouts: {ratio:.2f}x (goal <= 1.0x + noise)"
    )
    out = Path(__file__).resolve().parent / "results" / "curve_overhead.json"
    out.write_text(
        json.dumps(
            {"args": vars(a), "without": plain, "with": curved, "extra_over_rollouts": ratio}, indent=1
        )
    )


if __name__ == "__main__":
    main()
