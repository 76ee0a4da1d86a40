"""Does an image policy fail on the evaluation's object rather than on its placements? (issue 15)

    .venv/bin/python benchmarks/vision_object_shift.py [--data-dir paper-work/vision_lift]
        [--env-seeds 0,100000] [--episodes 50] [--eval-seed 100000] [--task lift]

robosuite draws some objects' sizes when it builds an env (Lift's cube: 2.0 to 2.2 cm a side, per
axis), and sdp's envs keep them for every episode (no hard reset). An evaluation builds its env with
its own seed, so it shows a cube that demos recorded in another env never showed. This rolls the
task's registered policy (from vision_lift.py's registry in --data-dir) out on the same placements,
episode_seed(--eval-seed, i), in envs built with each of --env-seeds: the demos' own env seed (0 by
default) shows their cube, the evaluation's shows its own. Placements and diffusion noise are the same
in every arm; only the object differs.

Prints a table and writes benchmarks/results/vision_object_shift.json.

Measured (session 16, 2-core AMD EPYC): the lift policy of `vision_lift.py --demos 200 --width 16
--batch 128 --lr 0.003 --steps 6000 --only lift` (demos from one env, seed 0) succeeded 0.62
[0.48, 0.74] with the demos' own cube and 0.58 [0.44, 0.71] with the evaluation's, 44 of 50 episodes
with the same outcome. So the cube it never saw costs it little: it is not why image lift stays
near 0.6.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

import sdp.sim.evaluate as evaluate_mod  # noqa: E402
from sdp.bundle import TaskPolicy  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.sim.envs import make_env  # noqa: E402
from sdp.sim.stats import wilson_interval  # noqa: E402
from service.registry import Registry  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "vision_object_shift.json"


def cube_size(env_seed: int, task: str) -> list[float] | None:
    """The half-extents (m) of the task's first box geom in an env built with `env_seed`."""
    env = make_env(task, env_seed)
    try:
        m = re.search(r'<geom[^>]*name="cube_g0"[^>]*size="([^"]+)"', env.model_xml())
        return [float(x) for x in m.group(1).split()] if m else None
    finally:
        env.close()


def rollouts(policy: Any, task: str, env_seed: int, episodes: int, eval_seed: int) -> dict[str, Any]:
    """`episodes` episodes on the placements of `eval_seed`, in an env built with `env_seed`."""
    real = evaluate_mod.make_env

    def built_with_env_seed(name: str, seed: int = 0, cameras: Any = None, **kw: Any) -> Any:
        return real(name, env_seed, cameras=cameras, **kw)

    evaluate_mod.make_env = built_with_env_seed  # the runner builds its env through this name
    try:
        t0 = time.perf_counter()
        res = evaluate_mod.evaluate(policy, task=task, episodes=episodes, seed=eval_seed, trace_episode=None)
    finally:
        evaluate_mod.make_env = real
    successes = [bool(e.success) for e in res.episodes]
    k = sum(successes)
    return {
        "env_seed": env_seed,
        "cube_half_extents_m": cube_size(env_seed, task),
        "success_rate": k / len(successes),
        "ci95": list(wilson_interval(k, len(successes))),
        "episode_success": successes,
        "mean_steps": sum(e.steps for e in res.episodes) / len(res.episodes),
        "wall_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-dir", type=Path, default=ROOT / "paper-work" / "vision_lift")
    ap.add_argument("--task", default="lift")
    ap.add_argument("--env-seeds", default="0,100000", help="comma-separated env construction seeds")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument(
        "--eval-seed", type=int, default=100_000, help="the placements: episode_seed(eval_seed, i)"
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    service = args.data_dir / "service"
    reg = Registry.from_url(f"sqlite:///{service / 'registry.db'}", service / "blobs")
    policy, version = reg.task_policy(args.task)
    arms = [
        rollouts(TaskPolicy(policy, args.task), args.task, int(s), args.episodes, args.eval_seed)
        for s in args.env_seeds.split(",")
    ]
    reg.dispose()
    print(
        f"\n{args.task} v{version} from {args.data_dir}, placements episode_seed({args.eval_seed}, i), i < {args.episodes}\n"
    )
    print("| env seed | cube half-extents (mm) | success | mean steps |\n|---|---|---|---|")
    for a in arms:
        size = " × ".join(f"{1e3 * x:.2f}" for x in a["cube_half_extents_m"] or [])
        lo, hi = a["ci95"]
        print(
            f"| {a['env_seed']} | {size} | {a['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] | {a['mean_steps']:.1f} |"
        )
    if len(arms) == 2:
        same = sum(x == y for x, y in zip(arms[0]["episode_success"], arms[1]["episode_success"]))
        print(f"\nepisodes with the same outcome in both arms: {same}/{args.episodes}")
    result = {
        "task": args.task,
        "version": version,
        "data_dir": str(args.data_dir),
        "eval_seed": args.eval_seed,
        "episodes": args.episodes,
        "arms": arms,
        "cpu": f"{cpu_model()} ({os.cpu_count()} cores)",
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
