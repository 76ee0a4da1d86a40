"""Per-chunk predict_action latency at batch 1 (DDIM steps as configured), vs expert-pool size.

Compares, in one run with interleaved rounds (this machine is shared and noisy):
- SDP (sparse dispatch) with 8, 16, 32 and 64 experts per layer;
- the same SDP models with a compute-every-expert-and-mask dispatch (the naive MoE);
- a dense model with the same active parameters (TCD, FFN width = top_k * expert_hidden);
- the FLOP-bound time: the chunk's FLOPs at this machine's fp32 matmul peak, measured now.

    python benchmarks/moe_dispatch.py [--rounds 15] [--threads 1] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from sdp.baselines import TCDPolicy
from sdp.config import ModelConfig, TaskSpec
from sdp.moe import MoELayer
from sdp.normalizer import Normalizer
from sdp.policy import SparseDiffusionPolicy
from sdp.stages import Stage, add_task

OBS = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
POOLS = (8, 16, 32, 64)


def compute_all_dispatch(self: MoELayer, xf: torch.Tensor, idx: torch.Tensor, gate: torch.Tensor, task: str):
    """The naive MoE: every candidate expert on every token, then keep the top-K (N x C work)."""
    outs = []
    for bi, _, _ in self._plan(task):
        b = self.banks[bi]
        h = F.gelu(torch.einsum("nd,edh->enh", xf, b.w1) + b.b1[:, None])  # (E, N, h)
        outs.append(torch.einsum("enh,ehd->end", h, b.w2) + b.b2[:, None])  # (E, N, d)
    every = torch.cat(outs).transpose(0, 1)  # (N, C, d)
    mask = torch.zeros(xf.shape[0], every.shape[1], dtype=xf.dtype).scatter(1, idx, gate)
    return (every * mask.unsqueeze(-1)).sum(1)


def make(policy_cls, cfg: ModelConfig) -> SparseDiffusionPolicy:
    torch.manual_seed(0)
    pol = policy_cls(cfg)
    spec = TaskSpec("t", OBS)
    add_task(pol, spec, Stage.BASE, {"t": Normalizer(spec.obs_dim, spec.action_dim)})
    with torch.no_grad():  # spread routing across the pool, as a trained router would
        for layer in pol.moe_layers:
            layer.routers["t"].weight.normal_(0, 1.0)
    return pol.eval()


def chunk_flops(cfg: ModelConfig, obs_dim: int) -> float:
    """Multiply-adds x 2 of one predict_action at batch 1 (all DDIM steps), active experts only."""
    d, H, S, To, K, h = (
        cfg.n_emb,
        cfg.horizon,
        1 + cfg.n_obs_steps,
        cfg.n_obs_steps,
        cfg.top_k,
        cfg.expert_hidden,
    )
    macs = H * cfg.action_dim * d + To * obs_dim * d + S * 8 * d * d + H * d * cfg.action_dim
    per_layer = 4 * H * d * d + 2 * H * H * d  # self-attention
    per_layer += 2 * H * d * d + S * 2 * d * d + 2 * H * S * d  # cross-attention
    per_layer += H * K * 2 * d * h + H * d * cfg.n_experts  # experts + router
    macs += cfg.n_layer * per_layer
    return 2.0 * macs * cfg.num_inference_steps


def matmul_peak(seconds: float = 1.0) -> float:
    a, b = torch.randn(512, 512), torch.randn(512, 512)
    for _ in range(5):
        a @ b
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        n += 1
    return 2 * 512**3 * n / (time.perf_counter() - t0)


def scheduler_step_us(n: int = 2000) -> dict[str, float]:
    """Per-step cost of our stateless DDIM step vs diffusers' DDIMScheduler.step, at batch 1."""
    from sdp.diffusion import NoiseSchedule

    x, eps = torch.randn(1, 10, 7), torch.randn(1, 10, 7)
    ours = NoiseSchedule(100)
    out = {}
    t0 = time.perf_counter()
    for _ in range(n):
        ours.ddim_step(eps, 50, x, 10)
    out["ours_us"] = (time.perf_counter() - t0) / n * 1e6
    try:
        from diffusers import DDIMScheduler
    except ImportError:
        return out
    ref = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True)
    ref.set_timesteps(10)
    t0 = time.perf_counter()
    for _ in range(n):
        ref.step(eps, 50, x)
    out["diffusers_us"] = (time.perf_counter() - t0) / n * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=15, help="interleaved rounds; each times every model")
    ap.add_argument("--calls", type=int, default=5, help="predict_action calls per model per round")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (serving default: 1)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="folder for the JSON")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    models: dict[str, tuple[SparseDiffusionPolicy, bool]] = {}
    for P in POOLS:
        cfg = ModelConfig(n_experts=P)
        models[f"sdp-{P}"] = (make(SparseDiffusionPolicy, cfg), False)
        models[f"all-experts-{P}"] = (models[f"sdp-{P}"][0], True)
    models["dense"] = (make(TCDPolicy, ModelConfig()), False)
    obs = {k: torch.randn(1, 2, d) for k, d in OBS.items()}
    times: dict[str, list[float]] = {k: [] for k in models}
    original = MoELayer._dispatch
    peaks = []
    for _ in range(args.rounds):
        peaks.append(matmul_peak(0.3))
        for name, (pol, naive) in models.items():
            MoELayer._dispatch = compute_all_dispatch if naive else original  # type: ignore[method-assign]
            g = torch.Generator().manual_seed(0)
            pol.predict_action(obs, "t", generator=g)  # warm
            t0 = time.perf_counter()
            for _ in range(args.calls):
                pol.predict_action(obs, "t", generator=g)
            times[name].append((time.perf_counter() - t0) / args.calls)
    MoELayer._dispatch = original  # type: ignore[method-assign]

    med = {k: statistics.median(v) for k, v in times.items()}
    peak = statistics.median(peaks)
    flops = chunk_flops(ModelConfig(), sum(OBS.values()))
    bound = flops / peak
    rows = []
    for name, t in med.items():
        rows.append({"model": name, "ms": t * 1e3, "vs_dense": t / med["dense"], "vs_flop_bound": t / bound})
    ratios = {
        "pool_64_over_8": med["sdp-64"] / med["sdp-8"],
        "pool_max_spread": max(med[f"sdp-{P}"] for P in POOLS) / min(med[f"sdp-{P}"] for P in POOLS),
        "sdp8_over_dense": med["sdp-8"] / med["dense"],
        "all_experts_64_over_sparse_64": med["all-experts-64"] / med["sdp-64"],
    }
    print(
        f"predict_action, batch 1, {ModelConfig().num_inference_steps} DDIM steps, torch threads {args.threads}"
    )
    print(
        f"fp32 matmul peak {peak / 1e9:.1f} GFLOP/s; chunk {flops / 1e6:.1f} MFLOP -> bound {bound * 1e3:.3f} ms\n"
    )
    print("| model | ms / chunk | x dense | x FLOP bound |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['model']} | {r['ms']:.2f} | {r['vs_dense']:.2f} | {r['vs_flop_bound']:.1f} |")
    print()
    for k, v in ratios.items():
        print(f"{k}: {v:.3f}")
    sched = scheduler_step_us()
    print("DDIM step (batch 1): " + ", ".join(f"{k} {v:.1f}" for k, v in sched.items()))
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "moe_dispatch",
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": args.threads},
        "torch": torch.__version__,
        "rounds": args.rounds,
        "calls": args.calls,
        "matmul_peak_gflops": peak / 1e9,
        "chunk_mflop": flops / 1e6,
        "rows": rows,
        "ratios": ratios,
        "ddim_step_us": sched,
        "goals": {"pool_max_spread": "<= 1.05", "sdp8_over_dense": "<= 1.15"},
    }
    (args.out / "moe_dispatch.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
