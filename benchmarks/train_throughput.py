"""Training throughput (samples/s) of the default model under the CPU settings the issue names.

Settings compared, interleaved in rounds so that machine noise hits them alike:
- fp32 vs bf16 autocast;
- SDPA's default CPU kernel (flash) vs the math backend;
- SDP vs the dense TCD model with the same active parameters.
The CPU model, torch's capability and whether the CPU has AMX bf16 tiles are recorded with the
result, and the last line gives best SDP / best dense samples/s, each on its fastest setting.
sdp.train.train runs the math backend on CPU (`attention_backend`), as this table chose.

    python benchmarks/train_throughput.py [--rounds 4] [--steps 6] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from contextlib import nullcontext
from pathlib import Path

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from sdp.baselines import TCDPolicy
from sdp.config import ModelConfig, TaskSpec
from sdp.data.dataset import WindowDataset
from sdp.data.synthetic import synthetic_demos
from sdp.machine import cpu_model, has_amx_bf16
from sdp.normalizer import Normalizer
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task
from sdp.train import autocast_context


def build(policy_cls, cfg: ModelConfig):
    torch.manual_seed(0)
    demos = synthetic_demos(0, 40, 60)
    spec = TaskSpec("t", demos.obs_dims)
    ds = WindowDataset(demos.episodes, spec, cfg)
    obs, act = ds.frames()
    pol = policy_cls(cfg)
    add_task(pol, spec, Stage.BASE, {"t": Normalizer.fit(obs, act)})
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-4)
    return pol, ds, opt


def step_time(pol, ds, opt, steps: int, batch: int, bf16: bool, math: bool) -> float:
    gen = torch.Generator().manual_seed(0)
    ctx = sdpa_kernel(SDPBackend.MATH) if math else nullcontext()
    t0 = time.perf_counter()
    with ctx:
        for _ in range(steps):
            b = ds.sample(batch, gen)
            with autocast_context(torch.device("cpu"), bf16):
                loss, _ = pol.compute_loss(b, "t")
            opt.zero_grad()
            loss.backward()
            opt.step()
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=6, help="optimizer steps per setting per round")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = ModelConfig()
    models = {"sdp": build(SparseDiffusionPolicy, cfg), "dense": build(TCDPolicy, cfg)}
    settings = [(m, bf16, math) for m in models for bf16 in (False, True) for math in (False, True)]
    for m, bf16, math in settings:  # warm up every path once
        step_time(*models[m], 1, args.batch, bf16, math)
    times: dict[tuple, list[float]] = {s: [] for s in settings}
    for _ in range(args.rounds):
        for s in settings:
            times[s].append(step_time(*models[s[0]], args.steps, args.batch, *s[1:]))
    base = statistics.median(times[("sdp", False, False)])
    rows = []
    print(
        f"{cpu_model()} ({torch.backends.cpu.get_cpu_capability()}, AMX bf16: {has_amx_bf16()}), batch {args.batch}, torch threads "
        f"{args.threads}, median of {args.rounds} rounds x {args.steps} steps\n"
    )
    print("| model | autocast | attention | samples/s | x sdp fp32 flash |\n|---|---|---|---|---|")
    for (m, bf16, math), ts in times.items():
        t = statistics.median(ts)
        rows.append(
            {
                "model": m,
                "bf16": bf16,
                "sdpa_math": math,
                "samples_per_s": args.batch / t,
                "speedup": base / t,
            }
        )
        print(
            f"| {m} | {'bf16' if bf16 else 'fp32'} | {'math' if math else 'default'} "
            f"| {args.batch / t:.0f} | {base / t:.2f} |"
        )
    best = {m: max(r["samples_per_s"] for r in rows if r["model"] == m) for m in models}
    print(f"\nbest SDP / best dense samples/s: {best['sdp'] / best['dense']:.2f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "train_throughput.json").write_text(
        json.dumps(
            {
                "benchmark": "train_throughput",
                "cpu_model": cpu_model(),
                "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                "amx_bf16": has_amx_bf16(),
                "torch": torch.__version__,
                "threads": args.threads,
                "batch": args.batch,
                "rows": rows,
                "best_sdp_over_best_dense": best["sdp"] / best["dense"],
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
