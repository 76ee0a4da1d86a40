"""Typed configuration: tasks, the model, and training. Every field has a default and is checked."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from sdp.data.types import canonical_obs_key

TASK_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
CROP_FRACTION = 76 / 84  # Diffusion Policy's crop: 76x76 windows of 84x84 frames
VISION_TEMPERATURE = (
    0.1  # TaskSpec.vision_temperature of new camera tasks (sdp.pipeline.task_spec_for): see vision.py
)
RANDOM_CROP = False  # TaskSpec.random_crop of new camera tasks (sdp.pipeline.task_spec_for): see vision.py


def _from_dict(cls: Any, data: dict[str, Any]) -> Any:
    """Build a dataclass from a dict, ignoring unknown keys (newer writers may add fields)."""
    names = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class TaskSpec:
    """What a task observes and does. Tasks may have different observation spaces."""

    name: str  # registry name, e.g. "lift"; letters, digits, '_' and '-'
    obs_dims: dict[str, int] = field(default_factory=dict)  # obs key -> dim, in the order fed to the encoder
    action_dim: int = 7  # Panda OSC_POSE: 6 arm deltas + gripper; another dim gets its own projections
    env: str | None = None  # robosuite env name (or short task name), for evaluation; None: no simulator
    encoder_hidden: int = 0  # obs encoder: 0 = one linear map; h > 0 adds a residual MLP (Do -> h -> d)
    norm_adapters: bool = False  # own scale and shift after each of the trunk's LayerNorms (see denoiser.py)
    ffn_adapter: int = 0  # r > 0: an own always-on MLP d -> r -> d beside each layer's MoE (see denoiser.py)
    own_trunk: bool = False  # own copy of the trunk's attention, cond_encoder and embeddings (denoiser.py)
    trunk_rank: int = 0  # r > 0: an own rank-r update of the trunk's attention and cond_encoder instead
    action_names: list[str] | None = None  # one name per action dimension (None: unnamed)
    cameras: list[str] = field(default_factory=list)  # camera keys (`agentview_image`), uint8 H x W x 3
    image_size: tuple[int, int] = (84, 84)  # (H, W) of every camera's frames
    crop_size: tuple[int, int] | None = None  # (h, w) crop, centre acting (see random_crop); None: 76/84
    # spatial softmax temperature of the task's cameras (sdp/vision.py): keypoint maps / T. 1.0 is
    # robomimic's and what tasks saved before this field ran; new camera tasks get VISION_TEMPERATURE
    vision_temperature: float = 1.0
    # training sees random crop_size windows (True: Diffusion Policy's augmentation, and what tasks
    # saved before this field ran) or the centre window it acts on; new camera tasks get RANDOM_CROP
    random_crop: bool = True

    def __post_init__(self) -> None:
        if not TASK_NAME_RE.match(self.name):
            raise ValueError(f"task name {self.name!r} must match {TASK_NAME_RE.pattern}")
        if not self.obs_dims and not self.cameras:
            raise ValueError(f"task {self.name!r} needs at least one observation key")
        self._check_cameras()
        canon = {}
        for k, d in self.obs_dims.items():
            ck = canonical_obs_key(k)
            if ck in canon:
                raise ValueError(f"observation key {k!r} is given twice (as {ck!r})")
            if int(d) <= 0:
                raise ValueError(f"observation key {k!r} must have a positive dim, got {d}")
            canon[ck] = int(d)
        self.obs_dims = canon
        if self.action_dim <= 0:
            raise ValueError(f"action_dim must be positive, got {self.action_dim}")
        if self.encoder_hidden < 0:
            raise ValueError(f"encoder_hidden must be >= 0, got {self.encoder_hidden}")
        if not self.vision_temperature > 0:
            raise ValueError(f"vision_temperature must be positive, got {self.vision_temperature}")
        if self.ffn_adapter < 0:
            raise ValueError(f"ffn_adapter must be >= 0, got {self.ffn_adapter}")
        if self.trunk_rank < 0:
            raise ValueError(f"trunk_rank must be >= 0, got {self.trunk_rank}")
        if self.trunk_rank > 0 and self.own_trunk:
            raise ValueError("own_trunk (a full copy) and trunk_rank (a low-rank one) exclude each other")
        if self.action_names is not None:
            self.action_names = [str(n) for n in self.action_names]
            if len(self.action_names) != self.action_dim:
                raise ValueError(
                    f"action_names has {len(self.action_names)} names, action_dim is {self.action_dim}"
                )

    def _check_cameras(self) -> None:
        self.cameras = [canonical_obs_key(k) for k in self.cameras]
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras repeat: {self.cameras}")
        both = [k for k in self.cameras if k in self.obs_dims]
        if both:
            raise ValueError(f"{both[0]!r} is both a camera and a low-dim observation key")
        H, W = (int(v) for v in self.image_size)
        if H < 1 or W < 1:
            raise ValueError(f"image_size must be positive (H, W), got {tuple(self.image_size)}")
        self.image_size = (H, W)
        if not self.cameras:
            self.crop_size = None
            return
        if self.crop_size is None:
            self.crop_size = (max(1, round(H * CROP_FRACTION)), max(1, round(W * CROP_FRACTION)))
        h, w = (int(v) for v in self.crop_size)
        if not (1 <= h <= H and 1 <= w <= W):
            raise ValueError(f"crop_size {(h, w)} must fit in image_size {(H, W)}")
        self.crop_size = (h, w)

    @property
    def obs_dim(self) -> int:
        """Low-dim observation numbers per frame (the normalizer's size; cameras are not counted)."""
        return sum(self.obs_dims.values())

    @property
    def obs_keys(self) -> list[str]:
        return list(self.obs_dims)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TaskSpec:
        return _from_dict(cls, data)


@dataclass
class ModelConfig:
    """Shape of the Sparse Diffusion Policy. Defaults are sized to train well on a 2-core CPU."""

    # sequence lengths (Diffusion Policy's robomimic settings)
    n_obs_steps: int = 2  # To: frames of observation history
    horizon: int = 10  # action tokens predicted per chunk
    n_action_steps: int = 8  # Ta: actions executed from each chunk
    action_dim: int = 7  # shared action space of the trunk
    # transformer
    n_layer: int = 4  # decoder blocks, each with one MoE layer
    n_head: int = 4  # attention heads
    n_emb: int = 128  # model width d
    p_drop: float = 0.0  # dropout; 0 on CPU (Bernoulli sampling costs a quarter of the step)
    # mixture of experts
    n_experts: int = 8  # experts per layer made by a base stage
    n_new_experts: int = 4  # experts per layer appended by a continual stage
    top_k: int = 2  # experts evaluated per token
    expert_hidden: int = 256  # expert MLP width h (d -> h -> d); K*h = the dense FFN's 4d
    renormalize_gates: bool = True  # gates = top-K softmax scores rescaled to sum to 1 (see moe.py)
    mi_weight: float = 0.01  # gamma in L = L_bc - gamma * sum_n I(T; E^n)
    # diffusion
    num_train_timesteps: int = 100  # DDPM steps during training
    num_inference_steps: int = 10  # DDIM steps when acting
    beta_schedule: str = "squaredcos_cap_v2"  # the only schedule Diffusion Policy uses for transformers
    clip_sample: bool = True  # clip predicted x0 to [-1, 1]
    # vision (tasks with cameras; sdp/vision.py)
    vision_encoder: str = "cnn"  # "cnn": small conv net with GroupNorm (CPU); "resnet18": ResNet-18-GN (GPU)
    vision_width: int = 32  # "cnn": channels of its first conv (then 2x, 2x)
    vision_keypoints: int = 32  # spatial-softmax keypoints per camera: 2x that many features per frame
    vision_shared: bool = (
        False  # one camera encoder in the trunk for every task: trained at base, then frozen
    )

    def __post_init__(self) -> None:
        positive = ("n_obs_steps", "horizon", "n_action_steps", "action_dim", "n_layer", "n_head", "n_emb")
        for name in positive + ("n_experts", "top_k", "expert_hidden", "num_train_timesteps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.n_new_experts < 0:
            raise ValueError(f"n_new_experts must be >= 0, got {self.n_new_experts}")
        if self.n_emb % self.n_head:
            raise ValueError(f"n_emb ({self.n_emb}) must be divisible by n_head ({self.n_head})")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps ({self.n_obs_steps - 1 + self.n_action_steps}) "
                f"must fit in horizon ({self.horizon})"
            )
        if self.top_k > self.n_experts:
            raise ValueError(f"top_k ({self.top_k}) cannot exceed n_experts ({self.n_experts})")
        if not 0.0 <= self.p_drop < 1.0:
            raise ValueError(f"p_drop must be in [0, 1), got {self.p_drop}")
        if self.mi_weight < 0:
            raise ValueError(f"mi_weight must be >= 0, got {self.mi_weight}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError("num_inference_steps must be in [1, num_train_timesteps]")
        if self.beta_schedule not in ("squaredcos_cap_v2", "linear"):
            raise ValueError(
                f"beta_schedule must be 'squaredcos_cap_v2' or 'linear', got {self.beta_schedule!r}"
            )
        if self.vision_encoder not in ("cnn", "resnet18"):
            raise ValueError(f"vision_encoder must be 'cnn' or 'resnet18', got {self.vision_encoder!r}")
        if self.vision_width <= 0 or self.vision_keypoints <= 0:
            raise ValueError("vision_width and vision_keypoints must be positive")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        return _from_dict(cls, data)


@dataclass
class TrainConfig:
    """Optimisation settings (AdamW + cosine with warmup, as Diffusion Policy's transformer)."""

    steps: int = 3000  # optimizer steps (ignored when epochs is set)
    epochs: int | None = None  # if set, train this many passes over the training windows
    batch_size: int = 256  # windows per step (per task per step in multitask)
    # peak learning rate; 1e-4 (the paper's) converges too slowly for CPU budgets. 3e-3 since session 7:
    # lift 3000 -> can 3000 steps on 100 default demos gave can 0.88 [0.76, 0.94] at 1e-3 and 0.98
    # [0.90, 1.00] at 3e-3 (lift 1.00 at both; stack from scratch, 1000 steps: 0.68 -> 0.90)
    lr: float = 3e-3
    # peak learning rate of transfer stages, which train ~1.5% of the parameters (None: `lr`). From the
    # lr-3e-3 lift -> can chain, 1000 steps (transfer_study.md, session 7): stack 0.76 at 3e-3, 0.84 at
    # 1e-2 (scratch 0.90 at 3e-3); bread 0.76 at 3e-3, 0.82 at 1e-2 (scratch 0.60)
    transfer_lr: float | None = 1e-2
    weight_decay: float = 1e-3  # AdamW weight decay on matrices (not on norms, biases, embeddings)
    betas: tuple[float, float] = (0.9, 0.95)  # AdamW betas
    warmup_steps: int = 100  # linear warmup before the cosine decay
    grad_clip: float = 1.0  # max global grad norm; 0 disables
    ema_decay: float = 0.995  # EMA of trainable params; 0 disables. Warmed up as min(decay, (1+s)/(10+s))
    seed: int = 0  # seeds parameters of new parts, batch sampling and diffusion noise
    device: str = "auto"  # "auto" picks CUDA when present, else CPU
    bf16: bool = False  # bf16 autocast; measured slower for SDP on CPU (train_throughput.py), use on CUDA
    val_fraction: float = 0.1  # demos held out for validation loss
    val_every: int = 500  # steps between validation losses (EMA weights) during training; 0: only at the end
    select: str = "last"  # registered weights: "last" (EMA at the end) or "best_val" (lowest validation loss)
    progress_every: int = 25  # steps between progress callbacks
    num_threads: int | None = None  # torch intra-op threads (None leaves torch's default)

    def __post_init__(self) -> None:
        if self.steps <= 0 and self.epochs is None:
            raise ValueError(f"steps must be positive, got {self.steps}")
        if self.epochs is not None and self.epochs <= 0:
            raise ValueError(f"epochs must be positive, got {self.epochs}")
        if self.batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.transfer_lr is not None and self.transfer_lr <= 0:
            raise ValueError(f"transfer_lr must be positive or null, got {self.transfer_lr}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.val_every < 0:
            raise ValueError(f"val_every must be >= 0, got {self.val_every}")
        if self.select not in ("last", "best_val"):
            raise ValueError(f"select must be 'last' or 'best_val', got {self.select!r}")
        if self.progress_every <= 0:
            raise ValueError("progress_every must be positive")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:i]', got {self.device!r}")
        self.betas = (float(self.betas[0]), float(self.betas[1]))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return _from_dict(cls, data)
