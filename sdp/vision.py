"""Vision encoders: a task's camera frames -> keypoint features, concatenated with its low-dim keys.

Each camera's uint8 (H, W, 3) frames are cropped (the centre window, in training and at inference;
tasks with `TaskSpec.random_crop` train on a random window per frame, as Diffusion Policy's
CropRandomizer), scaled to [0, 1], and go through a conv
trunk with GroupNorm (no BatchNorm: its running statistics would drift with the batch, and EMA
weights would not match them) and a spatial softmax (robomimic's SpatialSoftmax): per keypoint
channel, the expected (x, y) of its softmax over the image, in [-1, 1], at the task's temperature
(`TaskSpec.vision_temperature`: softmax(maps / T)). A camera gives
2 * `vision_keypoints` features per frame; the task's ObsEncoder (sdp/denoiser.py) maps them, with
the normalised low-dim keys, to its observation tokens.

The temperature: robomimic's 1.0 left our small CNN's keypoint maps almost flat (spatial std about
0.2 at initialisation), so every frame gave nearly the same features (their std over frames 0.003)
and an image lift policy learned to ignore its cameras: after 3000 steps, replacing its frames with
another demo's or with zeros changed its actions by < 1e-5, and it succeeded 0.42 on lift, what
proprioception alone gets. At T = 0.1 (the default for new camera tasks, `sdp.config.
VISION_TEMPERATURE`) the features spread 30x more and the same short stage relies on its frames
(`benchmarks/vision_probe.py`). Tasks saved before the field existed keep 1.0.

Random crops (session 17): with them, an image lift policy (200 demos, 3000 steps) learnt to ignore
its agentview camera. Its trunk's last maps became constant over the image (spatial std 1e-4, against
0.018 trained on centre windows), so every frame gave the same features, and replacing a demo's frames
with another demo's changed none of its actions. Its grasps closed 2-5 cm from the cube, uncorrelated
with where the cube was, and it lifted 0.40-0.60 in 50 episodes. The cube moves ±3 cm, a few agentview
pixels, while a 76-of-84 crop moves the whole image by up to ±4 pixels: in training the crop's shift
drowns the cube's, and the cheapest fit is to drop the camera. Trained on the centre window, the same
policy lifts 1.00 (`benchmarks/vision_lift.py`, docs/results.md). New camera tasks therefore train on
the centre window (`sdp.config.RANDOM_CROP`); the learn call's `random_crop` brings the augmentation
back (longer training and larger encoders, as in Diffusion Policy, may still want it). Tasks saved
before the field existed keep random crops.

Trunks (`ModelConfig.vision_encoder`):
- "cnn" (default): three 3x3 convs (w, 2w, 2w channels, each of stride 2), in the spirit of
  robomimic's and Diffusion Policy's low-cost encoders; about 12 MMAC and 58k parameters per camera
  for a 76x76 frame at w = 32: sized for CPU training.
- "resnet18": ResNet-18 with GroupNorm in place of BatchNorm (Diffusion Policy's encoder), its
  global pooling replaced by the spatial softmax; about 0.2 GMAC per 76x76 frame: for GPUs.

Ownership: by default each task owns one encoder per camera (in its ObsEncoder, saved in its
`obs_encoder` artifact), so a later stage cannot touch an older task's encoder. With
`ModelConfig.vision_shared`, one encoder serves every task and camera; it lives in the trunk, so the
base stage trains it and every later stage finds it frozen (sdp/stages.py), and each task owns only
its linear map from the features. It learns only from the base stage's cameras: after a state-only
base it stays at its random initialisation.

Exactness at inference: as in sdp/nn.py, when gradients are off each frame goes through the trunk
on its own (a batch of one), so a frame's features do not depend on the batch it is served in
(a conv's algorithm, like a GEMM's, may be chosen by the batch size).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from sdp.config import ModelConfig, TaskSpec

VISION_ENCODERS = ("cnn", "resnet18")


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with 16 channels per group (robomimic's replace_bn_with_gn), at least one group."""
    return nn.GroupNorm(max(1, channels // 16), channels)


def conv_gn(cin: int, cout: int, k: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), group_norm(cout), nn.ReLU(inplace=True)
    )


class SmallCNN(nn.Sequential):
    """Three 3x3 conv-GroupNorm-ReLU layers, 3 -> w -> 2w -> 2w channels, each of stride 2 (76x76 in,
    10x10 keypoint maps out). A last layer of stride 1 (19x19 maps) doubles the MACs; it measured
    about 30% slower per frame, forward and backward, at w = 32 on the 2-core dev CPU."""

    def __init__(self, width: int):
        super().__init__(
            conv_gn(3, width, 3, 2), conv_gn(width, 2 * width, 3, 2), conv_gn(2 * width, 2 * width, 3, 2)
        )
        self.out_channels = 2 * width


class BasicBlock(nn.Module):
    """ResNet's basic block, GroupNorm for BatchNorm."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.gn1 = group_norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.gn2 = group_norm(cout)
        self.down: nn.Sequential | None = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), group_norm(cout))

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.gn1(self.conv1(x)))
        y = self.gn2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class ResNet18GN(nn.Sequential):
    """ResNet-18's conv trunk (stem, 4 stages of 2 basic blocks) with GroupNorm; output stride 32."""

    def __init__(self) -> None:
        layers: list[nn.Module] = [
            nn.Conv2d(3, 64, 7, 2, 3, bias=False),
            group_norm(64),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1),
        ]
        cin = 64
        for cout, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            layers += [BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)]
            cin = cout
        super().__init__(*layers)
        self.out_channels = 512


class SpatialSoftmax(nn.Module):
    """(N, C, h, w) -> (N, 2K): a 1x1 conv to K keypoint maps, softmax over each map, and the expected
    (x, y) position under it, in [-1, 1] (robomimic's SpatialSoftmax, temperature 1)."""

    def __init__(self, channels: int, keypoints: int):
        super().__init__()
        self.keypoints = nn.Conv2d(channels, keypoints, 1)

    def forward(self, x: Tensor, temperature: float = 1.0) -> Tensor:
        maps = self.keypoints(x) / temperature  # (N, K, h, w); x / 1.0 is x, bit for bit
        N, K, h, w = maps.shape
        p = torch.softmax(maps.reshape(N, K, h * w), dim=-1).view(N, K, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=p.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=p.dtype)
        ex = (p.sum(2) * xs).sum(-1)  # (N, K): marginal over rows, then E[x]
        ey = (p.sum(3) * ys).sum(-1)  # (N, K)
        return torch.stack([ex, ey], dim=-1).reshape(N, 2 * K)


class CameraEncoder(nn.Module):
    """uint8 frames (N, h, w, 3), already cropped -> (N, 2K) keypoint features."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.trunk: SmallCNN | ResNet18GN = (
            SmallCNN(cfg.vision_width) if cfg.vision_encoder == "cnn" else ResNet18GN()
        )
        self.pool = SpatialSoftmax(self.trunk.out_channels, cfg.vision_keypoints)
        self.out_features = 2 * cfg.vision_keypoints

    def _one(self, x: Tensor, temperature: float) -> Tensor:
        return self.pool(self.trunk(x), temperature)

    def forward(self, frames: Tensor, temperature: float = 1.0) -> Tensor:
        """`temperature`: the task's spatial softmax temperature (TaskSpec.vision_temperature)."""
        x = frames.permute(0, 3, 1, 2).float().div_(255.0)  # (N, 3, h, w) in [0, 1]
        x = x.contiguous(memory_format=torch.channels_last)
        if torch.is_grad_enabled():
            return self._one(x, temperature)  # training: one batched pass
        # exact: frame by frame
        return torch.cat([self._one(x[i : i + 1], temperature) for i in range(x.shape[0])])


def crop(frames: Tensor, size: tuple[int, int], random: bool) -> Tensor:
    """frames (N, H, W, C) -> (N, h, w, C): each frame's own random window (torch's global RNG), or
    the centre window. uint8 in, uint8 out: the crop runs before any conversion to float."""
    N, H, W, _ = frames.shape
    h, w = size
    if (h, w) == (H, W):
        return frames
    if not random:
        top, left = (H - h) // 2, (W - w) // 2
        return frames[:, top : top + h, left : left + w]
    top = torch.randint(0, H - h + 1, (N, 1, 1))
    left = torch.randint(0, W - w + 1, (N, 1, 1))
    rows = (top + torch.arange(h).view(1, h, 1)).to(frames.device)  # (N, h, 1)
    cols = (left + torch.arange(w).view(1, 1, w)).to(frames.device)  # (N, 1, w)
    n = torch.arange(N, device=frames.device).view(N, 1, 1)
    return frames[n, rows, cols]  # (N, h, w, C)


class TaskVision(nn.Module):
    """One task's cameras: crop, encode (its own encoder per camera, or the shared one), concatenate.

    Random crops need `TaskSpec.random_crop`, `self.training` and gradients: a policy in train mode
    that is asked for actions (under no_grad or inference_mode) still sees the centre crop.
    """

    def __init__(self, spec: TaskSpec, cfg: ModelConfig):
        super().__init__()
        self.keys = list(spec.cameras)
        self.crop_size: tuple[int, int] = tuple(spec.crop_size or spec.image_size)  # type: ignore[assignment]
        self.feature_dim = len(self.keys) * 2 * cfg.vision_keypoints
        self.temperature = float(spec.vision_temperature)
        self.random_crop = bool(spec.random_crop)
        # per camera, in spec.cameras order (indexed: camera keys may hold dots, ModuleDict names may not)
        self.encoders = (
            nn.ModuleList() if cfg.vision_shared else nn.ModuleList(CameraEncoder(cfg) for _ in self.keys)
        )

    def forward(self, images: dict[str, Tensor], shared: CameraEncoder | None = None) -> Tensor:
        """images {key: (B, To, H, W, 3) uint8} -> (B, To, n_cameras * 2K)."""
        random = self.random_crop and self.training and torch.is_grad_enabled()
        feats = []
        for i, key in enumerate(self.keys):
            frames = images[key]
            B, To = frames.shape[:2]
            x = crop(frames.reshape(B * To, *frames.shape[2:]), self.crop_size, random)  # (B To, h, w, 3)
            enc = self.encoders[i] if len(self.encoders) else shared
            if enc is None:
                raise ValueError("vision_shared: the model's shared camera encoder was not passed")
            feats.append(enc(x, self.temperature).view(B, To, -1))  # (B, To, 2K)
        return torch.cat(feats, dim=-1)
