"""Evaluator throughput: rollouts per second with 2 worker processes vs 1, measured in one run.

    .venv/bin/python benchmarks/rollouts.py [--task lift] [--episodes 24] [--workers 2]

Drives the scripted demonstrator through `sdp.sim.evaluate.evaluate` (the same callable interface a
learned policy uses). Wall time includes starting the worker processes (spawn, robosuite import, env
build), so the ratio is what a user of `evaluate(workers=N)` gets. Prints a Markdown table and
writes benchmarks/results/rollouts.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdp.sim.evaluate import evaluate  # noqa: E402
from sdp.sim.scripted import make_scripted_policy  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "rollouts.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="lift")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    factory = functools.partial(make_scripted_policy, args.task)
    rows = []
    for workers in (1, args.workers):
        res = evaluate(
            policy_factory=factory, task=args.task, episodes=args.episodes, seed=args.seed, workers=workers
        )
        steps = sum(e.steps for e in res.episodes)
        rows.append(
            {
                "workers": workers,
                "episodes": res.n_episodes,
                "successes": res.successes,
                "steps": steps,
                "wall_time_s": res.wall_time,
                "rollouts_per_s": res.n_episodes / res.wall_time,
                "steps_per_s": steps / res.wall_time,
                "episode_signature": [(e.seed, e.success, e.steps) for e in res.episodes],
            }
        )
    base, par = rows
    ratio = par["rollouts_per_s"] / base["rollouts_per_s"]
    same = base["episode_signature"] == par["episode_signature"]
    print(f"task {args.task}, {args.episodes} episodes, {os.cpu_count()} CPUs")
    print()
    print("| workers | episodes | successes | env steps | wall time (s) | rollouts/s | steps/s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['workers']} | {r['episodes']} | {r['successes']} | {r['steps']} | {r['wall_time_s']:.1f} "
            f"| {r['rollouts_per_s']:.3f} | {r['steps_per_s']:.0f} |"
        )
    print()
    print(f"speed-up {args.workers} vs 1 workers: {ratio:.2f}x (identical episodes: {same})")
    for r in rows:
        r.pop("episode_signature")
    meta = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "task": args.task,
        "seed": args.seed,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {"meta": meta, "results": rows, "speedup": ratio, "identical_episodes": same}
    args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
