"""Does an image policy look at its cameras? A short in-library lift stage from two cameras plus
proprioception (no object state) per spatial-softmax temperature, then three probes (issue 15):

- feature spread: the std over frames of each keypoint feature (sdp/vision.py), mean over features;
  near 0 means every frame gives the same features, i.e. the cameras carry nothing;
- reliance: the first action's squared error against the demo's, with the true frames and with
  the frames of another demo at the same step (the cube elsewhere): a policy that ignores its cameras
  scores the same on both;
- the validation BC loss of the stage.

    python benchmarks/vision_probe.py --demos paper-work/vision_lift/lift_im84.hdf5 \
        [--temperatures 1,0.1] [--steps 800] [--batch 64]

Writes benchmarks/results/vision_probe.json.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.vision_lift import KEYS  # noqa: E402 - the keys of its run
from sdp.bundle import TaskPolicy  # noqa: E402
from sdp.config import ModelConfig, TrainConfig  # noqa: E402
from sdp.data.robomimic import read_demos  # noqa: E402
from sdp.data.types import DemoSet  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.pipeline import run_stage  # noqa: E402
from sdp.policy import SparseDiffusionPolicy  # noqa: E402


def history(demos: DemoSet, e: int, t: int, To: int, frames_from: int | None = None) -> dict[str, np.ndarray]:
    """Episode e's observation history ending at step t; camera frames from episode `frames_from`."""
    ep = demos.episodes[e]
    idx = [max(0, t - To + 1 + i) for i in range(To)]
    h = {k: v[idx] for k, v in ep.obs.items()}
    src = demos.episodes[e if frames_from is None else frames_from]
    for k, v in src.images.items():
        h[k] = v[[min(i, len(v) - 1) for i in idx]]
    return h


def probes(policy: SparseDiffusionPolicy, task: str, demos: DemoSet, n: int = 60) -> dict[str, float]:
    spec = policy.tasks[task]
    tp = TaskPolicy(policy, task)
    rng = np.random.default_rng(0)
    errs: dict[str, list[float]] = {"true": [], "other": []}
    feats = []
    vision = policy.denoiser.obs_encoders[task].vision
    for _ in range(n):
        e = int(rng.integers(len(demos.episodes)))
        t = int(rng.integers(len(demos.episodes[e].actions)))
        other = (e + 1 + int(rng.integers(len(demos.episodes) - 1))) % len(demos.episodes)
        for arm, src in (("true", None), ("other", other)):
            tp.reset(0)
            a = tp(history(demos, e, t, tp.n_obs_steps, src))[0]
            errs[arm].append(float(np.mean((a - demos.episodes[e].actions[t]) ** 2)))
        frames = {k: torch.as_tensor(demos.episodes[e].images[k][t : t + 1])[None] for k in spec.cameras}
        with torch.no_grad():
            feats.append(vision(frames)[0, 0])
    spread = torch.stack(feats).std(0).mean()
    true, other = float(np.mean(errs["true"])), float(np.mean(errs["other"]))
    return {
        "feature_spread": float(spread),
        "mse_true": true,
        "mse_other_frames": other,
        "reliance": other / true,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--demos", type=Path, required=True, help="lift demos with both cameras (vision_lift.py's)"
    )
    ap.add_argument("--temperatures", default="1,0.1", help="comma-separated spatial softmax temperatures")
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--width", type=int, default=16, help="channels of the cnn's first conv")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/vision_probe.json"))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    demos = read_demos(a.demos, obs_keys=KEYS)
    rows: list[dict[str, Any]] = []
    for temp in (float(x) for x in a.temperatures.split(",")):
        policy = SparseDiffusionPolicy(ModelConfig(vision_width=a.width))
        cfg = TrainConfig(steps=a.steps, batch_size=a.batch, **({"lr": a.lr} if a.lr else {}))
        t0 = time.perf_counter()
        res = run_stage(
            policy, "base", {"lift": demos}, cfg, obs_keys={"lift": KEYS}, vision_temperature=temp
        )
        row: dict[str, Any] = {
            "temperature": temp,
            "train_wall_s": round(time.perf_counter() - t0, 1),
            "samples_per_s": round(res.train.samples_per_s, 1),
            "final_loss": res.train.final_loss,
            "val_loss": res.train.val_history[-1][1] if res.train.val_history else None,
            **probes(policy, "lift", demos),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    print("\n| T | val BC loss | feature spread | MSE true frames | MSE other demo's frames | other ÷ true |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        val = r["val_loss"]
        val_s = f"{sum(val.values()) / len(val):.4f}" if isinstance(val, dict) else "—"
        print(
            f"| {r['temperature']:g} | {val_s} | {r['feature_spread']:.4f} | {r['mse_true']:.4f} | "
            f"{r['mse_other_frames']:.4f} | {r['reliance']:.2f} |"
        )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(
        json.dumps(
            {
                "benchmark": "vision_probe",
                "cpu_model": cpu_model(),
                "args": vars(a) | {"demos": str(a.demos), "out": str(a.out)},
                "rows": rows,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
