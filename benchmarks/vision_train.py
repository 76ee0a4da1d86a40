"""Training throughput (samples/s) of image tasks on this CPU, and each encoder's trainable share.

The default image lift task: two cameras (agentview, robot0_eye_in_hand) at 84x84, cropped to 76,
plus proprioception (robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos), To = 2 frames, on the
default ModelConfig. A sample is one training window: 2 cameras x 2 frames = 4 images through the
encoder, forward and backward. Settings are interleaved in rounds so that background load hits them
alike; the state-only lift task (same model, no cameras) is the reference row.

    .venv/bin/python benchmarks/vision_train.py [--rounds 3] [--steps 3] [--batch 64] [--threads 2]
        [--encoders cnn:32,cnn:16,resnet18]

Second table: trainable parameters of each stage (base lift, continual can, transfer stack, all with
cameras) with the task's own encoders (the default) and with one shared encoder frozen after base.

Prints Markdown tables and writes benchmarks/results/vision_train.json with the CPU and load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdp.config import ModelConfig, TaskSpec  # noqa: E402
from sdp.data.dataset import WindowDataset  # noqa: E402
from sdp.data.synthetic import synthetic_image_demos  # noqa: E402
from sdp.normalizer import Normalizer  # noqa: E402
from sdp.pipeline import TRANSFER_ENCODER_HIDDEN, transfer_ffn_adapter  # noqa: E402
from sdp.policy import SparseDiffusionPolicy  # noqa: E402
from sdp.stages import Stage, add_task  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "vision_train.json"
CAMERAS = ["agentview_image", "robot0_eye_in_hand_image"]
PROPRIO = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def cpu_model() -> str:
    for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def lift_spec(name: str = "lift", cameras: bool = True, **kw) -> TaskSpec:
    obs = dict(PROPRIO) if cameras else {"object": 10, **PROPRIO}
    return TaskSpec(name, obs, cameras=CAMERAS if cameras else [], image_size=(84, 84), **kw)


def build(cfg: ModelConfig, cameras: bool):
    torch.manual_seed(0)
    demos = synthetic_image_demos(n_episodes=8, length=40, size=84, cameras=tuple(CAMERAS))
    for ep in demos.episodes:  # the proprio keys of lift, and (state-only) a 10-d object key
        T = len(ep)
        ep.obs = {k: torch.randn(T, d).numpy() for k, d in (PROPRIO | {"object": 10}).items()}
    spec = lift_spec(cameras=cameras)
    ds = WindowDataset(demos.episodes, spec, cfg)
    obs, act = ds.frames()
    pol = SparseDiffusionPolicy(cfg)
    add_task(pol, spec, Stage.BASE, {"lift": Normalizer.fit(obs, act)})
    pol.train()
    opt = torch.optim.AdamW([p for p in pol.parameters() if p.requires_grad], lr=1e-4)
    return pol, ds, opt


def step_time(pol, ds, opt, steps: int, batch: int) -> float:
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    for _ in range(steps):
        loss, _ = pol.compute_loss(ds.sample(batch, gen), "lift")
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (time.perf_counter() - t0) / steps


def encoder_cfg(name: str) -> ModelConfig:
    kind, _, width = name.partition(":")
    return ModelConfig(vision_encoder=kind, vision_width=int(width or 32))


def trainable_shares(shared: bool) -> list[dict]:
    cfg = ModelConfig(vision_shared=shared)
    pol = SparseDiffusionPolicy(cfg)
    rows = []
    for name, stage in (("lift", Stage.BASE), ("can", Stage.CONTINUAL), ("stack", Stage.TRANSFER)):
        transfer = stage is Stage.TRANSFER  # as sdp.pipeline.run_stage makes it
        spec = lift_spec(
            name,
            norm_adapters=transfer,
            encoder_hidden=TRANSFER_ENCODER_HIDDEN if transfer else 0,
            ffn_adapter=transfer_ffn_adapter(cfg) if transfer else 0,
        )
        add_task(pol, spec, stage, {name: Normalizer(spec.obs_dim, spec.action_dim)})
        c = pol.param_counts(name)
        vision = sum(
            p.numel()
            for n, p in pol.named_parameters()
            if p.requires_grad and (".vision." in n or n.startswith("denoiser.vision."))
        )
        rows.append(
            {
                "encoder": "shared, frozen after base" if shared else "own per task (default)",
                "stage": f"{stage.value} ({name})",
                "trainable": c["trainable"],
                "of_which_vision": vision,
                "total": c["total"],
                "share": c["trainable"] / c["total"],
            }
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3, help="optimizer steps per setting per round")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--encoders", default="cnn:32,cnn:16,resnet18", help="kind[:width], comma-separated")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    models = {"state only (lift)": build(ModelConfig(), cameras=False)}
    for name in args.encoders.split(","):
        models[f"2 cameras 84x84, {name}"] = build(encoder_cfg(name), cameras=True)
    for m in models.values():  # warm up every path once
        step_time(*m, 1, args.batch)
    times: dict[str, list[float]] = {k: [] for k in models}
    for _ in range(args.rounds):
        for k, m in models.items():
            times[k].append(step_time(*m, args.steps, args.batch))
    load_after = os.getloadavg()[0]
    print(
        f"{cpu_model()}, {os.cpu_count()} cores, torch threads {args.threads}, load average "
        f"{load_before:.1f} before and {load_after:.1f} after; batch {args.batch}, median of "
        f"{args.rounds} rounds x {args.steps} steps\n"
    )
    rows = []
    print("| setting | samples/s | s per step |\n|---|---|---|")
    for k, ts in times.items():
        t = statistics.median(ts)
        rows.append({"setting": k, "samples_per_s": args.batch / t, "step_s": t})
        print(f"| {k} | {args.batch / t:.1f} | {t:.2f} |")
    shares = trainable_shares(False) + trainable_shares(True)
    print("\n| encoder | stage | trainable | of which vision | total | share |\n|---|---|---|---|---|---|")
    for r in shares:
        print(
            f"| {r['encoder']} | {r['stage']} | {r['trainable']:,} | {r['of_which_vision']:,} | "
            f"{r['total']:,} | {r['share']:.2%} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "benchmark": "vision_train",
                "cpu": cpu_model(),
                "threads": args.threads,
                "batch": args.batch,
                "load_average": [load_before, load_after],
                "throughput": rows,
                "trainable": shares,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
