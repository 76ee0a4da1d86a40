"""Success of a saved policy when some observation keys carry Gaussian noise (robosuite rollouts).

Why (issue 15): an image lift policy's encoders locate the cube to about 0.7-0.9 cm RMSE from its
frames (benchmarks/vision_locate.py), where a state policy reads the cube's position exactly. Does
that much error alone cost lift half its successes? This evaluates a state policy with i.i.d. noise
added to the named keys of every frame it is given (each call draws anew, as each camera frame would
give its own estimate), at several noise levels, on the same episodes (seeds) as the noiseless run.
`--per-episode` draws it once per episode instead (a biased estimate, as a miscalibrated encoder
might give). `--sigmas` are the RMS lengths of the noise vector of each key, in metres (per axis: sigma / sqrt(dim)).

    python benchmarks/obs_noise.py --policy paper-work/transfer/policies/lift__no-yaw --task lift \
        --keys cube_pos,gripper_to_cube_pos --sigmas 0,0.005,0.009,0.015 [--episodes 50] [--workers 2]

Writes benchmarks/results/obs_noise.json (with the CPU model).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import argparse  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from benchmarks.tables import snapshot  # noqa: E402
from sdp.bundle import TaskPolicy  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.sim.evaluate import evaluate  # noqa: E402

EVAL_SEED = 100_000  # as the transfer study's evaluations


class NoisyObs:
    """A TaskPolicy whose named observation keys get noise of RMS length `sigma` on every frame."""

    def __init__(self, policy: TaskPolicy, keys: list[str], sigma: float, per_episode: bool = False):
        self.policy, self.keys, self.sigma, self.per_episode = policy, keys, sigma, per_episode
        self.n_obs_steps = policy.n_obs_steps
        self.rng = np.random.default_rng(0)
        self.offsets: dict[str, np.ndarray] = {}

    def reset(self, seed: int = 0) -> None:
        self.policy.reset(seed)
        self.rng = np.random.default_rng(seed + 7)  # the noise differs from the policy's own draws
        self.offsets = {}

    def _noise(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        scale = self.sigma / np.sqrt(shape[-1])
        if not self.per_episode:
            return self.rng.normal(0.0, scale, shape)
        if key not in self.offsets:  # one offset for the whole episode: a biased estimate
            self.offsets[key] = self.rng.normal(0.0, scale, shape[-1:])
        return np.broadcast_to(self.offsets[key], shape)

    def __call__(self, obs_history: dict[str, np.ndarray]) -> np.ndarray:
        obs = dict(obs_history)
        for k in self.keys:
            obs[k] = (obs[k] + self._noise(k, obs[k].shape)).astype(np.float32)
        return self.policy(obs)


def noisy_policy(folder: str, task: str, keys: list[str], sigma: float, per_episode: bool) -> NoisyObs:
    return NoisyObs(TaskPolicy(snapshot.load(Path(folder)), task, 0), keys, sigma, per_episode)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--policy", type=Path, required=True, help="a saved policy folder (benchmarks/tables/snapshot)"
    )
    ap.add_argument("--task", required=True)
    ap.add_argument("--keys", required=True, help="observation keys to add noise to, comma-separated")
    ap.add_argument(
        "--sigmas", default="0,0.005,0.009,0.015", help="RMS noise lengths in metres, comma-separated"
    )
    ap.add_argument(
        "--per-episode",
        action="store_true",
        help="draw each key's noise once per episode (a biased estimate) instead of on every frame",
    )
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parent / "results" / "obs_noise.json"
    )
    a = ap.parse_args()
    keys = a.keys.split(",")
    rows: list[dict[str, Any]] = []
    for sigma in (float(s) for s in a.sigmas.split(",")):
        t0 = time.perf_counter()
        factory = functools.partial(noisy_policy, str(a.policy), a.task, keys, sigma, a.per_episode)
        res = evaluate(
            policy_factory=factory, task=a.task, episodes=a.episodes, seed=EVAL_SEED, workers=a.workers
        )
        d = res.to_dict()
        row = {
            "sigma_m": sigma,
            "success_rate": d["success_rate"],
            "ci95": d["ci95"],
            "n_episodes": d["n_episodes"],
            "successes": d["successes"],
            "mean_steps": d["mean_steps"],
            "wall_s": round(time.perf_counter() - t0, 1),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    kind = "once per episode" if a.per_episode else "on every frame"
    print(f"\n{a.task}, noise on {', '.join(keys)}, {kind}\n\n| noise RMS (cm) | success |\n|---|---|")
    for r in rows:
        lo, hi = r["ci95"]
        print(
            f"| {100 * r['sigma_m']:.1f} | {r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}] n={r['n_episodes']} |"
        )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(
        json.dumps(
            {
                "benchmark": "obs_noise",
                "cpu_model": cpu_model(),
                "args": {k: str(v) for k, v in vars(a).items()},
                "rows": rows,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
