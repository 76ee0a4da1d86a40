"""Expert-usage statistics and golden actions, computed after a stage is trained.

- Usage: per layer, p(E | task) (mean router probability; the MI loss's constant for later stages)
  and the top-K selection frequency (the dashboard's histogram), over the task's training windows at
  random diffusion steps, as the router sees them in training.
- Golden actions: a fixed-seed action chunk on fixed observations. They are recomputed after every
  later stage and must be bit-identical: the proof that nothing an older task uses has changed.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sdp.data.dataset import WindowDataset
from sdp.moe import RoutingRecord
from sdp.policy import SparseDiffusionPolicy

GOLDEN_SEED = 1234
GOLDEN_BATCH = 4


@torch.no_grad()
def compute_usage(
    policy: SparseDiffusionPolicy, task: str, ds: WindowDataset, n_windows: int = 1024, seed: int = 0
) -> list[dict[str, list[float] | list[int]]]:
    """Per layer: {"candidates", "p" (mean router probability), "frequency" (top-K share, sums to 1)}.

    Also writes them into the task's router buffers (`usage`, `frequency`), which are saved with it.
    """
    gen = torch.Generator().manual_seed(seed)
    device = next(policy.parameters()).device
    idx = torch.randperm(len(ds), generator=gen)[:n_windows]
    batch = ds.get(idx)
    obs, images = policy.inputs({k: v.to(device) for k, v in batch["obs"].items()}, task)
    action = policy.normalizers[task].normalize_action(batch["action"].to(device))
    noise = torch.randn(action.shape, generator=gen).to(device)
    t = torch.randint(0, policy.schedule.T, (action.shape[0],), generator=gen).to(device)
    record = RoutingRecord()
    policy.denoiser(policy.schedule.add_noise(action, noise, t), t, obs, task, record=record, images=images)
    out = []
    for layer, probs, choices in zip(policy.moe_layers, record.probs, record.choices):
        router = layer.routers[task]
        C = len(router.candidates)
        p = probs.mean(0)  # (C,)
        freq = torch.bincount(choices.reshape(-1), minlength=C).float()
        freq = freq / freq.sum()
        router.usage.copy_(p)
        router.frequency.copy_(freq)
        out.append({"candidates": list(router.candidates), "p": p.tolist(), "frequency": freq.tolist()})
    return out


def golden_observations(policy: SparseDiffusionPolicy, task: str) -> dict[str, Tensor]:
    """Fixed observations inside the task's data range, derived from its normalizer alone; camera
    frames (B, To, H, W, 3) are fixed uniform noise, one seed per camera."""
    spec = policy.tasks[task]
    norm = policy.normalizers[task]
    To = policy.cfg.n_obs_steps
    grid = torch.linspace(-0.9, 0.9, GOLDEN_BATCH * To).view(GOLDEN_BATCH, To, 1)  # (B, To, 1)
    lo, hi = norm.obs_min.cpu(), norm.obs_max.cpu()
    frames = lo + (grid + 1) / 2 * (hi - lo)  # (B, To, Do)
    out, i = {}, 0
    for key, dim in spec.obs_dims.items():
        out[key] = frames[..., i : i + dim].contiguous()
        i += dim
    for j, key in enumerate(spec.cameras):
        g = torch.Generator().manual_seed(GOLDEN_SEED + 1 + j)
        shape = (GOLDEN_BATCH, To, *spec.image_size, 3)
        out[key] = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    return out


def golden_actions(policy: SparseDiffusionPolicy, task: str) -> Tensor:
    """(GOLDEN_BATCH, Ta, Da) actions for the golden observations with a fixed seed."""
    gen = torch.Generator().manual_seed(GOLDEN_SEED)
    return policy.predict_action(golden_observations(policy, task), task, generator=gen).cpu()


def task_expert_mi(policy: SparseDiffusionPolicy, stat: str = "frequency") -> list[float]:
    """I(T; E^n) per MoE layer, in nats, over every task of the policy, from the statistics stored
    with their routers (compute_usage): `frequency` counts top-K selections (the paper's Appendix A),
    `usage` is the mean router probability (what the MI loss sees). 0 with fewer than two tasks."""
    from sdp.mi_loss import mutual_information, task_expert_matrix

    out = []
    for layer in policy.moe_layers:
        routers = {t: r for t, r in layer.routers.items() if t in policy.tasks}
        if len(routers) < 2:
            out.append(0.0)
            continue
        rows = {t: getattr(r, stat).detach().float().cpu() for t, r in routers.items()}
        cands = {t: r.candidates for t, r in routers.items()}
        ids = sorted({e for c in cands.values() for e in c})
        out.append(float(mutual_information(task_expert_matrix(rows, cands, ids))))
    return out
