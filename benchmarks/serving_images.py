"""Image `/act` over real HTTP against in-process `predict_action`, as benchmarks/serving.py does for
state: the default image lift task (agentview and robot0_eye_in_hand at 84x84, cropped to 76, plus
proprioception; default ModelConfig, small CNN), against a uvicorn subprocess.

    .venv/bin/python benchmarks/serving_images.py [--requests 40] [--threads 1]

Conditions, interleaved request by request (the machine is shared and noisy) and reported as p50:
- in-process: `predict_action` on tensors, batch 1 (the floor);
- /act with each frame encoding a client may send: raw uint8 with a shape (what sdp.client sends),
  base64 PNG per frame, and nested JSON arrays;
- decode only: service.serving.prepare_obs on each parsed body, in this process (what the server
  adds before the policy runs, after JSON parsing), to split the HTTP overhead.

The frames are uniform noise, PNG's worst case: camera pictures compress, noise does not.

Prints a Markdown table and writes benchmarks/results/serving_images.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.serving import start_server  # noqa: E402
from sdp.artifacts import export_stage  # noqa: E402
from sdp.client import obs_value  # noqa: E402
from sdp.config import ModelConfig, TaskSpec, TrainConfig  # noqa: E402
from sdp.data.dataset import WindowDataset  # noqa: E402
from sdp.data.synthetic import synthetic_image_demos  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.normalizer import Normalizer  # noqa: E402
from sdp.stages import Stage, add_task  # noqa: E402
from sdp.train import train  # noqa: E402
from sdp.usage import compute_usage  # noqa: E402
from service.db import upgrade  # noqa: E402
from service.frames import encode_png  # noqa: E402
from service.registry import Registry  # noqa: E402
from service.serving import prepare_obs  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "serving_images.json"
CAMERAS = ["agentview_image", "robot0_eye_in_hand_image"]
PROPRIO = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
TRAIN = TrainConfig(steps=2, batch_size=8, warmup_steps=1, progress_every=1, val_fraction=0.0)


def register_lift(reg: Registry) -> Any:
    """The image lift task, trained 2 steps (latency does not depend on the weights), registered."""
    policy, lib = reg.build_policy_for_stage("lift", "auto", ModelConfig())
    spec = TaskSpec("lift", dict(PROPRIO), cameras=CAMERAS, image_size=(84, 84))
    demos = synthetic_image_demos(n_episodes=2, length=20, size=84, cameras=tuple(CAMERAS))
    for ep in demos.episodes:
        ep.obs = {
            k: np.random.default_rng(0).normal(size=(len(ep), d)).astype(np.float32)
            for k, d in PROPRIO.items()
        }
    ds = WindowDataset(demos.episodes, spec, policy.cfg)
    ids = reg.allocate_expert_ids("job-lift", policy.cfg.n_experts)
    add_task(policy, spec, Stage(lib.mode), {"lift": Normalizer.fit(*ds.frames())}, new_expert_ids=ids)
    train(policy, {"lift": ds}, TRAIN)
    compute_usage(policy, "lift", ds, n_windows=32)
    reg.register_stage("job-lift", export_stage(policy, lib.mode, ["lift"], ids))
    return reg.task_policy("lift")[0]


def history(i: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(i)
    obs = {k: rng.uniform(-1, 1, (2, d)).astype(np.float32) for k, d in PROPRIO.items()}
    obs.update({k: rng.integers(0, 256, (2, 84, 84, 3), dtype=np.uint8) for k in CAMERAS})
    return obs


def bodies(obs: dict[str, np.ndarray], seed: int) -> dict[str, dict[str, Any]]:
    low = {k: obs[k].tolist() for k in PROPRIO}
    return {
        "raw uint8 + shape": {"obs": {k: obs_value(v) for k, v in obs.items()}, "seed": seed},
        "base64 PNG": {"obs": {**low, **{k: [encode_png(f) for f in obs[k]] for k in CAMERAS}}, "seed": seed},
        "nested arrays": {"obs": {**low, **{k: obs[k].tolist() for k in CAMERAS}}, "seed": seed},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--requests", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1, help="torch threads, here and in the server")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/registry.db"
        upgrade(url)
        reg = Registry.from_url(url)
        policy = register_lift(reg)
        spec = policy.tasks["lift"]
        proc, base = start_server(url, Path(tmp) / "data", args.threads)
        times: dict[str, list[float]] = {"in-process predict_action": []}
        sizes: dict[str, int] = {}
        try:
            with httpx.Client(timeout=120) as client:
                for i in range(-2, args.requests):  # two warm-up rounds
                    obs = history(i + 2)
                    tensors = {k: torch.from_numpy(v)[None] for k, v in obs.items()}
                    t0 = time.perf_counter()
                    policy.predict_action(tensors, "lift", generator=torch.Generator().manual_seed(i + 2))
                    dt = {"in-process predict_action": time.perf_counter() - t0}
                    for name, body in bodies(obs, i + 2).items():
                        data = json.dumps(body).encode()
                        sizes[name] = len(data)
                        parsed = json.loads(data)["obs"]
                        t0 = time.perf_counter()
                        prepare_obs(spec, policy.cfg.n_obs_steps, parsed)
                        dt[f"decode only: {name}"] = time.perf_counter() - t0
                        t0 = time.perf_counter()
                        r = client.post(
                            f"{base}/policy/lift/act",
                            content=data,
                            headers={"content-type": "application/json"},
                        )
                        dt[f"/act: {name}"] = time.perf_counter() - t0
                        r.raise_for_status()
                    if i >= 0:
                        for k, v in dt.items():
                            times.setdefault(k, []).append(v)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
            reg.dispose()
    load_after = os.getloadavg()[0]
    floor = statistics.median(times["in-process predict_action"])
    print(
        f"{cpu_model()}, {os.cpu_count()} cores, torch threads {args.threads}, load average {load_before:.1f} "
        f"before and {load_after:.1f} after; p50 of {args.requests} requests per condition, interleaved\n"
    )
    print("| condition | body KiB | p50 ms | x in-process |\n|---|---|---|---|")
    rows = []
    for k in sorted(times, key=lambda k: (not k.startswith("in-"), not k.startswith("/act"), k)):
        p50 = statistics.median(times[k])
        name = k.split(": ", 1)[-1]
        size = sizes.get(name) if ":" in k else None
        rows.append({"condition": k, "body_bytes": size, "p50_ms": p50 * 1000, "ratio": p50 / floor})
        kib = f"{size / 1024:.0f}" if size else ""
        print(f"| {k} | {kib} | {p50 * 1000:.1f} | {p50 / floor:.2f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "benchmark": "serving_images",
                "cpu": cpu_model(),
                "threads": args.threads,
                "load_average": [load_before, load_after],
                "rows": rows,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
