"""Float16 expert weights against float32: success on the same episodes, and the actions' difference.

Why (issue 17): at batch 1 a large pool's `/act` pays for the bytes of the experts it routes to.
`SDP_EXPERT_DTYPE=float16` halves them (sdp.kernels). The served actions are then not float32's
bit for bit. This measures whether that costs anything that matters, on a saved policy:
- robosuite rollouts of each task with float32 and with float16 experts, on the same episode seeds
  (the evaluator's policy noise is seeded too, so an episode differs only by the weights' dtype);
- open-loop: predict_action on a fixed batch of observations and noise with both, the largest and
  the mean absolute action difference (actions in the task's units, after unnormalisation), and how
  many router choices differ.

    python benchmarks/expert_dtype.py --policy paper-work/transfer/policies/can__chain-lr3 \
        --tasks lift,can [--episodes 50] [--workers 2]

Writes benchmarks/results/expert_dtype.json (with the CPU model).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402

from benchmarks.tables import inlib, snapshot  # noqa: E402
from sdp import kernels  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.moe import RoutingRecord  # noqa: E402
from sdp.policy import SparseDiffusionPolicy  # noqa: E402

EVAL_SEED = 100_000  # as the transfer study's evaluations
DTYPES = ("float32", "float16")


def open_loop(policy: SparseDiffusionPolicy, task: str, batch: int = 64) -> dict[str, Any]:
    """Actions and routing of both dtypes on the same observations (uniform in the box of the
    training data's per-dimension range, the normaliser's [min, max]) and the same noise."""
    spec = policy.tasks[task]
    gen = torch.Generator().manual_seed(0)
    norm = policy.normalizers[task]
    u = torch.rand(batch, policy.cfg.n_obs_steps, spec.obs_dim, generator=gen)
    raw = norm.obs_min + (norm.obs_max - norm.obs_min) * u
    obs, start = {}, 0
    for key, d in spec.obs_dims.items():
        obs[key] = raw[..., start : start + d]
        start += d
    noise = torch.randn(batch, policy.cfg.horizon, spec.action_dim, generator=gen)
    out, routes = {}, {}
    for dtype in DTYPES:
        kernels.set_expert_dtype(dtype)
        rec = RoutingRecord()
        with torch.inference_mode():
            out[dtype] = policy.predict_action(obs, task, noise=noise, record=rec)
        routes[dtype] = torch.stack(rec.choices) if rec.choices else None  # None: a dense model
    kernels.set_expert_dtype("float32")
    diff = (out["float16"] - out["float32"]).abs()
    changed = None
    if routes["float32"] is not None:
        changed = (routes["float16"] != routes["float32"]).any(-1).float().mean().item()
    return {
        "batch": batch,
        "max_abs_action_diff": diff.max().item(),
        "mean_abs_action_diff": diff.mean().item(),
        "action_scale": out["float32"].abs().mean().item(),
        "routed_tokens_with_another_choice": changed,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--policy", type=Path, required=True, help="a saved policy folder (benchmarks.tables.snapshot)"
    )
    ap.add_argument("--tasks", required=True, help="comma-separated tasks of that policy")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2, help="rollout processes")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="folder for the JSON")
    a = ap.parse_args()
    if not kernels.available("step"):
        sys.exit("the native kernels do not build here: float16 experts are a kernel option")
    policy = snapshot.load(a.policy)
    result: dict[str, Any] = {
        "benchmark": "expert_dtype",
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "policy": str(a.policy),
        "episodes": a.episodes,
        "workers": a.workers,
        "seed": EVAL_SEED,
        "tasks": {},
    }
    print("| task | float32 | float16 | same outcome | max abs action diff (open loop) | routes changed |")
    print("|---|---|---|---|---|---|")
    for task in a.tasks.split(","):
        row: dict[str, Any] = {"open_loop": open_loop(policy, task)}
        for dtype in DTYPES:
            kernels.set_expert_dtype(dtype)  # this process rolls out too, beside the spawned ones
            t0 = time.perf_counter()
            row[dtype] = inlib.evaluate_saved(a.policy, task, a.episodes, EVAL_SEED, None, a.workers)
            row[dtype]["wall_s"] = time.perf_counter() - t0
            row[dtype]["kernels"] = kernels.kernel_name()
        kernels.set_expert_dtype("float32")
        same = sum(
            x == y for x, y in zip(row["float32"]["episode_success"], row["float16"]["episode_success"])
        )
        row["same_outcome"] = same
        result["tasks"][task] = row
        f32, f16, ol = row["float32"], row["float16"], row["open_loop"]

        def cell(r: dict) -> str:
            return f"{r['success_rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]"

        print(
            f"| {task} | {cell(f32)} | {cell(f16)} | {same}/{a.episodes} | {ol['max_abs_action_diff']:.2e} "
            f"(mean {ol['mean_abs_action_diff']:.1e}, actions ~{ol['action_scale']:.2f}) "
            f"| {'-' if ol['routed_tokens_with_another_choice'] is None else format(ol['routed_tokens_with_another_choice'], '.1%')} |"
        )
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "expert_dtype.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
