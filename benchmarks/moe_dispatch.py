"""Per-chunk predict_action latency at batch 1 (DDIM steps as configured), vs expert-pool size.

Compares, in one run with interleaved rounds (this machine is shared and noisy), medians:
- SDP with 8, 16, 32 and 64 experts per layer (a router over the whole pool, spread as a new
  task's may be), on the default inference path (sdp.kernels where they build);
- the same SDP models with a compute-every-expert-and-mask dispatch (the naive MoE);
- a dense model with the same active parameters (TCD, FFN width = top_k * expert_hidden);
- what each change of the fast path bought (issue 17), on sdp-8, sdp-64 and dense: `torch` is the
  path before it (torch ops only, the memory recomputed every DDIM step), then the native MoE
  dispatch, native linear rows, the memory and cross-attention keys/values once per chunk, native
  attention, and the whole denoising step in one native call (sdp.kernels.step; = the default);
- sdp-8, sdp-64 and dense with float16 expert (and dense FFN) weights (`SDP_EXPERT_DTYPE=float16`,
  sdp.kernels.EXPERT_HALF): half the bytes a large pool reads per step;
- the FLOP bound (the chunk's FLOPs at this machine's fp32 matmul peak, measured now) and a
  memory bound (the weight bytes a chunk must read, from the routing it really did, at this
  machine's single-core read bandwidth for a buffer larger than L2, measured now).

    python benchmarks/moe_dispatch.py [--rounds 15] [--threads 1] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from sdp import kernels
from sdp.baselines import TCDPolicy
from sdp.config import ModelConfig, TaskSpec
from sdp.machine import cpu_model
from sdp.moe import MoELayer, RoutingRecord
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


def read_bandwidth(mib: int = 64, seconds: float = 0.3) -> float:
    """Bytes/s one thread reads from a buffer larger than L2 (summing it)."""
    a = torch.ones(mib * 2**20 // 4)
    a.sum()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a.sum()
        n += 1
    return a.numel() * 4 * n / (time.perf_counter() - t0)


def chunk_bytes(pol: SparseDiffusionPolicy, obs: dict[str, torch.Tensor], half: bool = False) -> float:
    """Weight bytes one predict_action must read at least: every shared weight once per DDIM step,
    and each step's distinct experts in each layer (from the routing of a real call) once. `half`:
    the experts' (and a dense model's FFN) matrices in float16, their biases in float32."""
    steps = pol.cfg.num_inference_steps

    def nbytes(p: torch.Tensor) -> int:
        return p.numel() * (2 if half and p.dim() >= 2 else 4)

    named = list(pol.denoiser.named_parameters())
    ffn = ".fc" if not pol.moe_layers else ".banks."  # dense FFN (sdp.baselines) or expert banks
    shared = sum(p.numel() * 4 for n, p in named if ffn not in n)
    if not pol.moe_layers:
        return float((shared + sum(nbytes(p) for n, p in named if ffn in n)) * steps)
    rec = RoutingRecord()
    pol.predict_action(obs, "t", generator=torch.Generator().manual_seed(0), record=rec)
    per_expert = sum(nbytes(p[0]) for p in pol.moe_layers[0].banks[0].parameters())
    experts = sum(len(c.unique()) for c in rec.choices) * per_expert  # one entry per (step, layer)
    return float(shared * steps + experts)


def predict_stepwise(
    pol: SparseDiffusionPolicy, obs: dict[str, torch.Tensor], task: str, generator: torch.Generator
) -> torch.Tensor:
    """predict_action as it was before the memory was computed once: the whole denoiser each step."""
    cfg = pol.cfg
    with torch.inference_mode():
        o = pol.obs_tensor(obs, task)
        x = torch.randn((o.shape[0], cfg.horizon, cfg.action_dim), generator=generator)
        for t in pol.schedule.ddim_timesteps(cfg.num_inference_steps):
            eps = pol.denoiser(x, torch.full((o.shape[0],), t, dtype=torch.long), o, task)
            x = pol.schedule.ddim_step(eps, t, x, cfg.num_inference_steps)
    return x


# (arm, native kinds enabled, memory once per chunk): each change of issue 17 in turn
ABLATION = [
    ("torch", set(), False),
    ("+moe kernel", {"moe"}, False),
    ("+linear kernel", {"moe", "linear"}, False),
    ("+memory once", {"moe", "linear"}, True),
    ("+attention kernel", {"moe", "linear", "attention"}, True),
    ("+fused step", {"moe", "linear", "attention", "step"}, True),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=15, help="interleaved rounds; each times every arm")
    ap.add_argument("--calls", type=int, default=5, help="predict_action calls per arm per round")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (serving default: 1)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="folder for the JSON")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    native = set(kernels.ENABLED) if kernels.available() else set()

    pols = {f"sdp-{P}": make(SparseDiffusionPolicy, ModelConfig(n_experts=P)) for P in POOLS}
    pols["dense"] = make(TCDPolicy, ModelConfig())
    # arm name -> (policy, dispatch: "sparse" | "all", native kinds, memory once, float16 experts)
    arms: dict[str, tuple[SparseDiffusionPolicy, str, set[str], bool, bool]] = {}
    for P in POOLS:
        arms[f"sdp-{P}"] = (pols[f"sdp-{P}"], "sparse", native, True, False)
        arms[f"all-experts-{P}"] = (pols[f"sdp-{P}"], "all", native, True, False)
    arms["dense"] = (pols["dense"], "sparse", native, True, False)
    for base in ("sdp-8", "sdp-64", "dense"):
        for name, kinds, once in ABLATION[:-1]:  # the last one is the default path, timed above
            if kinds <= native:
                arms[f"{base} {name}"] = (pols[base], "sparse", kinds, once, False)
        if "moe" in native and (base != "dense" or "step" in native):  # a dense FFN: fused step only
            arms[f"{base} f16"] = (pols[base], "sparse", native, True, True)
    obs = {k: torch.randn(1, 2, d) for k, d in OBS.items()}
    times: dict[str, list[float]] = {k: [] for k in arms}
    original, native_check = MoELayer._dispatch, MoELayer.__dict__["_native"]  # the staticmethod itself
    never_native = staticmethod(lambda xf: False)  # the naive arm: router in torch, then its dispatch
    table_of, no_table = MoELayer.inference_table, lambda self, task: None  # (and so, no native table)
    peaks, bws = [], []
    for _ in range(args.rounds):
        peaks.append(matmul_peak(0.3))
        bws.append(read_bandwidth())
        for name, (pol, dispatch, kinds, once, half) in arms.items():
            MoELayer._dispatch = compute_all_dispatch if dispatch == "all" else original  # type: ignore[method-assign]
            MoELayer._native = never_native if dispatch == "all" else native_check  # type: ignore[method-assign]
            MoELayer.inference_table = no_table if dispatch == "all" else table_of  # type: ignore[method-assign]
            kernels.ENABLED = set(kinds)
            kernels.EXPERT_HALF = half
            g = torch.Generator().manual_seed(0)
            call = pol.predict_action if once else functools.partial(predict_stepwise, pol)
            call(obs, "t", generator=g)  # warm (packs weights for this arm's kernels)
            t0 = time.perf_counter()
            for _ in range(args.calls):
                call(obs, "t", generator=g)
            times[name].append((time.perf_counter() - t0) / args.calls)
    MoELayer._dispatch = original  # type: ignore[method-assign]
    MoELayer._native = native_check  # type: ignore[method-assign]
    MoELayer.inference_table = table_of  # type: ignore[method-assign]
    kernels.ENABLED = native
    kernels.EXPERT_HALF = False

    med = {k: statistics.median(v) for k, v in times.items()}
    peak, bw = statistics.median(peaks), statistics.median(bws)
    flops = chunk_flops(ModelConfig(), sum(OBS.values()))
    bound = flops / peak
    mem_bound = {k: chunk_bytes(p, obs) / bw for k, p in pols.items()}
    mem_bound.update({f"{k} f16": chunk_bytes(p, obs, half=True) / bw for k, p in pols.items()})
    rows = []
    for name, t in med.items():
        base = name.split()[0]
        roof = None
        if not name.startswith("all-"):
            roof = max(bound, mem_bound[f"{base} f16" if name.endswith(" f16") else base])
        rows.append(
            {
                "model": name,
                "ms": t * 1e3,
                "vs_dense": t / med["dense"],
                "vs_flop_bound": t / bound,
                "vs_roofline": t / roof if roof else None,
            }
        )
    ratios = {
        "pool_64_over_8": med["sdp-64"] / med["sdp-8"],
        "pool_max_spread": max(med[f"sdp-{P}"] for P in POOLS) / min(med[f"sdp-{P}"] for P in POOLS),
        "sdp8_over_dense": med["sdp-8"] / med["dense"],
        "sdp8_over_flop_bound": med["sdp-8"] / bound,
        "sdp8_over_roofline": med["sdp-8"] / max(bound, mem_bound["sdp-8"]),
        "all_experts_64_over_sparse_64": med["all-experts-64"] / med["sdp-64"],
    }
    for base in ("sdp-8", "sdp-64", "dense"):
        if f"{base} torch" in med:
            ratios[f"{base}_torch_over_fast"] = med[f"{base} torch"] / med[base]
    if "sdp-64 f16" in med:
        ratios["pool_64_over_8_f16"] = med["sdp-64 f16"] / med["sdp-8 f16"]
        ratios["sdp8_over_dense_f16"] = med["sdp-8 f16"] / med["dense f16"]
        for base in ("sdp-8", "sdp-64", "dense"):
            ratios[f"{base}_f16_over_f32"] = med[f"{base} f16"] / med[base]
    if "sdp-64 torch" in med and "sdp-8 torch" in med:
        ratios["pool_64_over_8_torch"] = med["sdp-64 torch"] / med["sdp-8 torch"]
        ratios["sdp8_over_dense_torch"] = med["sdp-8 torch"] / med["dense torch"]
    machine = {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "threads": args.threads,
        "kernels": kernels.kernel_name(),
        "load_avg_1m": os.getloadavg()[0],
    }
    print(
        f"predict_action, batch 1, {ModelConfig().num_inference_steps} DDIM steps, torch threads {args.threads}, "
        f"{machine['cpu']}, kernels {machine['kernels']}, load {machine['load_avg_1m']:.1f}"
    )
    print(
        f"fp32 matmul peak {peak / 1e9:.1f} GFLOP/s; chunk {flops / 1e6:.1f} MFLOP -> FLOP bound {bound * 1e3:.3f} ms; "
        f"read bandwidth {bw / 1e9:.1f} GB/s -> memory bound sdp-8 {mem_bound['sdp-8'] * 1e3:.2f} ms, "
        f"sdp-64 {mem_bound['sdp-64'] * 1e3:.2f} ms, dense {mem_bound['dense'] * 1e3:.2f} ms; "
        f"float16 experts: sdp-8 {mem_bound['sdp-8 f16'] * 1e3:.2f} ms, sdp-64 {mem_bound['sdp-64 f16'] * 1e3:.2f} ms\n"
    )
    print(
        "| model | ms / chunk | x dense | x FLOP bound | x max(FLOP, memory) bound |\n|---|---|---|---|---|"
    )
    for r in rows:
        roof = f"{r['vs_roofline']:.1f}" if r["vs_roofline"] else "-"
        print(f"| {r['model']} | {r['ms']:.2f} | {r['vs_dense']:.2f} | {r['vs_flop_bound']:.1f} | {roof} |")
    print()
    for k, v in ratios.items():
        print(f"{k}: {v:.3f}")
    sched = scheduler_step_us()
    print("DDIM step (batch 1): " + ", ".join(f"{k} {v:.1f}" for k, v in sched.items()))
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "moe_dispatch",
        "machine": machine,
        "torch": torch.__version__,
        "rounds": args.rounds,
        "calls": args.calls,
        "matmul_peak_gflops": peak / 1e9,
        "read_bandwidth_gbs": bw / 1e9,
        "chunk_mflop": flops / 1e6,
        "memory_bound_ms": {k: v * 1e3 for k, v in mem_bound.items()},
        "rows": rows,
        "ratios": ratios,
        "ddim_step_us": sched,
        "goals": {"pool_64_over_8": "<= 1.05", "sdp8_over_dense": "<= 1.15", "sdp8_over_flop_bound": "<= 3"},
    }
    (args.out / "moe_dispatch.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
