"""Training loop: AdamW, cosine schedule with warmup, EMA of the trainable parameters.

Only parameters with `requires_grad` are optimised and averaged, so frozen parts (the trunk and old
experts in a continual stage) stay bit-identical. Multitask runs sample tasks round-robin, one task
per step.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field

import torch
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel

from sdp.config import TrainConfig
from sdp.data.dataset import WindowDataset
from sdp.policy import SparseDiffusionPolicy


class Cancelled(Exception):
    """Raised between steps when the cancel check says so. The policy is left as it was mid-run."""


@dataclass
class Progress:
    step: int
    total_steps: int
    loss: float
    lr: float
    samples_per_s: float
    eta_s: float
    task: str
    parts: dict[str, float] = field(default_factory=dict)  # e.g. {"bc": ..., "mi": ...}


@dataclass
class TrainResult:
    steps: int
    wall_s: float
    samples_per_s: float
    final_loss: float
    history: list[tuple[int, float]]  # (step, mean loss since the previous report)
    val_loss: dict[str, float]  # per task, BC loss on held-out windows, of the weights returned
    val_history: list[tuple[int, dict[str, float]]] = field(default_factory=list)  # (step, per-task val loss)
    selected_step: int = 0  # the step whose (EMA) weights the policy holds at the end


def select_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def autocast_context(device: torch.device, enabled: bool) -> AbstractContextManager:
    """bf16 autocast where it pays: CUDA, or a CPU with AMX/AVX512-BF16 (else plain fp32)."""
    if not enabled:
        return nullcontext()
    if device.type == "cpu" and torch.backends.cpu.get_cpu_capability() not in ("AVX512", "AMX"):
        return nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def attention_backend(device: torch.device) -> AbstractContextManager:
    """SDPA's math backend on CPU: the default (flash) kernel works per (batch, head) block, which
    for the policy's short sequences (10 action tokens, 3 memory tokens) is mostly overhead. On a
    2-core AMD EPYC (AVX2) a training step ran 1.41x faster with math (benchmarks/train_throughput.py,
    fp32, 2 threads). CUDA keeps its default kernels."""
    return sdpa_kernel(SDPBackend.MATH) if device.type == "cpu" else nullcontext()


def param_groups(params: list[tuple[str, nn.Parameter]], weight_decay: float) -> list[dict]:
    """Decay matrices (linear and expert weights); not biases, norms, embeddings or routers."""
    decay, no_decay = [], []
    for name, p in params:
        is_matrix = p.dim() >= 2 and not name.endswith("pos_emb") and ".routers." not in name
        (decay if is_matrix else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def cosine_lr(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


class EMA:
    """Exponential moving average of a list of parameters, warmed up as min(decay, (1+s)/(10+s))."""

    def __init__(self, params: list[nn.Parameter], decay: float):
        self.params, self.decay = params, decay
        self.shadow = [p.detach().clone() for p in params]
        self.steps = 0

    @torch.no_grad()
    def update(self) -> None:
        self.steps += 1
        d = min(self.decay, (1 + self.steps) / (10 + self.steps))
        torch._foreach_lerp_(self.shadow, [p.detach() for p in self.params], 1 - d)

    @torch.no_grad()
    def copy_to_params(self) -> None:
        for s, p in zip(self.shadow, self.params):
            p.copy_(s)


Checkpoint = Callable[[int, SparseDiffusionPolicy], None]


class _Checkpoints:
    """Validation points during training: EMA weights swapped in, validation loss, the caller's hook,
    and (with select="best_val") a copy of the weights with the lowest mean validation loss."""

    def __init__(self, policy, params, ema, cfg, val_datasets, hook):  # noqa: ANN001 - internal
        self.policy, self.params, self.ema, self.cfg = policy, params, ema, cfg
        self.val = {t: d for t, d in (val_datasets or {}).items() if len(d)}
        self.hook: Checkpoint | None = hook
        self.history: list[tuple[int, dict[str, float]]] = []
        self.best: tuple[float, int, list[torch.Tensor], dict[str, float]] | None = None
        self.wall_s = 0.0  # time spent here, kept out of the training throughput

    @torch.no_grad()
    def __call__(self, step: int) -> None:
        t0 = time.perf_counter()
        weights = self.ema.shadow if self.ema is not None else [p.detach() for p in self.params]
        live: list[torch.Tensor] = []
        if self.ema is not None:  # swap the EMA weights in (without EMA the live weights are them)
            live = [p.detach().clone() for p in self.params]
            for w, p in zip(weights, self.params):
                p.copy_(w)
        self.policy.eval()
        try:
            losses = {t: validation_loss(self.policy, d, self.cfg.seed) for t, d in self.val.items()}
            self.history.append((step, losses))
            if self.hook is not None:
                self.hook(step, self.policy)
        finally:
            for v, p in zip(live, self.params):
                p.copy_(v)
            self.policy.train()
        if self.cfg.select == "best_val" and losses:
            mean = sum(losses.values()) / len(losses)
            if self.best is None or mean < self.best[0]:
                self.best = (mean, step, [w.detach().clone() for w in weights], losses)
        self.wall_s += time.perf_counter() - t0

    @torch.no_grad()
    def finish(self, steps: int) -> tuple[int, dict[str, float]]:
        """Leave the selected weights in the policy; return (their step, their validation losses)."""
        self(steps)
        step, losses = steps, self.history[-1][1]
        if self.best is not None and self.best[1] != steps:
            _, step, weights, losses = self.best
            for w, p in zip(weights, self.params):
                p.copy_(w)
        elif self.ema is not None:
            self.ema.copy_to_params()
        self.policy.eval()
        return step, dict(losses)


def train(
    policy: SparseDiffusionPolicy,
    datasets: dict[str, WindowDataset],
    cfg: TrainConfig,
    progress: Callable[[Progress], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    val_datasets: dict[str, WindowDataset] | None = None,
    on_checkpoint: Checkpoint | None = None,
    with_mi: bool = True,
    checkpoint_every: int = 0,
) -> TrainResult:
    """Train the policy's trainable parameters on `datasets` (task -> windows).

    Every `cfg.val_every` steps, every `checkpoint_every` steps (if > 0: then also at step 0, before
    any training) and at the end, the EMA weights are swapped in, the validation loss is recorded and
    `on_checkpoint(step, policy)` is called (e.g. to run rollouts: their time is kept out of the
    reported throughput). The policy ends with
    the EMA weights of the last step, or with `cfg.select="best_val"` those of the lowest mean
    validation loss. `with_mi=False` trains on the BC loss alone (transfer stages do).
    """
    if not datasets:
        raise ValueError("train() needs at least one task's dataset")
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    device = select_device(cfg.device)
    policy.to(device).train()
    named = [(n, p) for n, p in policy.named_parameters() if p.requires_grad]
    if not named:
        raise ValueError("nothing to train: no parameter has requires_grad")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    noise_gen = torch.Generator(device=device).manual_seed(cfg.seed + 1)
    opt = torch.optim.AdamW(param_groups(named, cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
    tasks = list(datasets)
    steps = cfg.steps
    if cfg.epochs is not None:
        steps = max(1, math.ceil(cfg.epochs * sum(len(d) for d in datasets.values()) / cfg.batch_size))
    warmup = min(cfg.warmup_steps, max(1, steps // 10))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: cosine_lr(s, steps, warmup))
    params = [p for _, p in named]
    ema = EMA(params, cfg.ema_decay) if cfg.ema_decay > 0 else None
    checkpoints = _Checkpoints(policy, params, ema, cfg, val_datasets, on_checkpoint)
    history: list[tuple[int, float]] = []
    if checkpoint_every < 0:
        raise ValueError(f"checkpoint_every must be >= 0, got {checkpoint_every}")
    t0 = time.perf_counter()
    if checkpoint_every:
        checkpoints(0)
    window_loss, window_n, parts = 0.0, 0, {}
    last = float("nan")
    for step in range(steps):
        if should_cancel is not None and should_cancel():
            raise Cancelled(f"cancelled at step {step} of {steps}")
        task = tasks[step % len(tasks)]
        batch = _to_device(datasets[task].sample(cfg.batch_size, gen), device)
        with attention_backend(device):
            with autocast_context(device, cfg.bf16):
                loss, parts = policy.compute_loss(batch, task, generator=noise_gen, with_mi=with_mi)
            opt.zero_grad(set_to_none=True)
            loss.backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        sched.step()
        if ema is not None:
            ema.update()
        last = float(loss.detach())
        if not math.isfinite(last):
            raise FloatingPointError(f"loss became {last} at step {step} (task {task!r}); lower the lr")
        window_loss += last
        window_n += 1
        done = step + 1
        if done % cfg.progress_every == 0 or done == steps:
            history.append((done, window_loss / window_n))
            if progress is not None:
                el = time.perf_counter() - t0 - checkpoints.wall_s
                sps = done * cfg.batch_size / el
                progress(
                    Progress(
                        step=done,
                        total_steps=steps,
                        loss=window_loss / window_n,
                        lr=sched.get_last_lr()[0],
                        samples_per_s=sps,
                        eta_s=(steps - done) * cfg.batch_size / sps,
                        task=task,
                        parts=dict(parts),
                    )
                )
            window_loss, window_n = 0.0, 0
        due = any(n and done % n == 0 for n in (cfg.val_every, checkpoint_every))
        if due and done < steps:
            checkpoints(done)
    wall = time.perf_counter() - t0 - checkpoints.wall_s
    selected, val = checkpoints.finish(steps)
    return TrainResult(
        steps, wall, steps * cfg.batch_size / wall, last, history, val, checkpoints.history, selected
    )


def _to_device(batch: dict, device: torch.device) -> dict:
    if device.type == "cpu":
        return batch
    return {"obs": {k: v.to(device) for k, v in batch["obs"].items()}, "action": batch["action"].to(device)}


@torch.no_grad()
def validation_loss(policy: SparseDiffusionPolicy, ds: WindowDataset, seed: int, n: int = 512) -> float:
    """Mean BC loss on up to n fixed windows, with fixed noise and timesteps."""
    device = next(policy.parameters()).device
    gen = torch.Generator().manual_seed(seed + 12345)
    idx = torch.randperm(len(ds), generator=gen)[:n]
    batch = _to_device(ds.get(idx), device)
    gen_noise = torch.Generator(device=device).manual_seed(seed)
    with attention_backend(device):
        loss, _ = policy.compute_loss(batch, ds.spec.name, generator=gen_noise, with_mi=False)
    return float(loss)
