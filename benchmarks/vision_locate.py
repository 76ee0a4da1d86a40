"""Can the camera encoder see where the cube is? A supervised probe of the encoder's capacity (issue 15).

An image lift policy reaches about 0.5 where the same policy from object state reaches 1.00, and
`vision_probe.py` found that it relies on its frames only weakly. Either the encoder cannot localise
the cube at this resolution, or behaviour cloning does not teach it to. This probe separates the two:
the task's camera encoders (sdp.vision.CameraEncoder, one per camera, random 76x76 crops as in
training, the centre crop for the held-out frames) plus one linear layer are trained by regression,
from the frames alone (no proprioception), to the cube's position and the gripper-to-cube vector
(lift's `object` key: cube_pos, cube_quat, gripper_to_cube_pos). The held-out error is in cm, against
the error of always predicting the mean (what frames that carry nothing give), and the cube's yaw
(mod 90°, in degrees).

Two more rows read the features of frozen encoders with a ridge-regression probe (centre crops):
`random` (encoders at their initialisation) and `bc:N` (the encoders of an image lift policy trained
N steps by behaviour cloning, sdp.pipeline.run_stage as a learn job does, on the same demos'
training episodes): how much of the cube's position behaviour cloning has put into the features.

    python benchmarks/vision_locate.py --demos paper-work/vision_lift/lift_im84.hdf5 \
        [--variants cnn:32@0.1,random,bc:800] [--steps 1500] [--batch 64] [--threads 2]

Writes benchmarks/results/vision_locate.json (with the CPU model).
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
from torch import Tensor, nn  # noqa: E402

from sdp.config import ModelConfig  # noqa: E402
from sdp.data.robomimic import read_demos  # noqa: E402
from sdp.machine import cpu_model  # noqa: E402
from sdp.sim.scripted import yaw_of  # noqa: E402
from sdp.vision import CameraEncoder, crop  # noqa: E402

CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")
# lift's `object` key: cube_pos (0:3), cube_quat (3:7), gripper_to_cube_pos (7:10). The targets' columns:
# the two vectors (errors in cm), and the cube's yaw as (cos 4θ, sin 4θ) (a cube looks the same every
# 90°; the scripted demonstrator turns the gripper to the nearest pair of faces, so a policy must see it)
TARGETS = {"cube_pos": slice(0, 3), "gripper_to_cube": slice(3, 6), "yaw": slice(6, 8)}


def target_columns(obj: np.ndarray) -> np.ndarray:
    yaw = np.array([yaw_of(q) for q in obj[:, 3:7]])
    return np.concatenate([obj[:, 0:3], obj[:, 7:10], np.stack([np.cos(4 * yaw), np.sin(4 * yaw)], 1)], 1)


def frames_and_targets(
    path: Path, cameras: tuple[str, ...]
) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray]]:
    demos = read_demos(path, obs_keys=["object", *cameras])
    frames = [{k: ep.images[k] for k in cameras} for ep in demos.episodes]
    targets = [target_columns(ep.obs["object"]) for ep in demos.episodes]
    return frames, targets


def stack(
    frames: list[dict[str, np.ndarray]], targets: list[np.ndarray], eps: list[int]
) -> tuple[dict, Tensor]:
    imgs = {k: torch.from_numpy(np.concatenate([frames[e][k] for e in eps])) for k in frames[0]}
    return imgs, torch.from_numpy(np.concatenate([targets[e] for e in eps])).float()


class Locator(nn.Module):
    def __init__(self, cfg: ModelConfig, cameras: tuple[str, ...], temperature: float, n_out: int):
        super().__init__()
        self.cameras, self.temperature = cameras, temperature
        self.encoders = nn.ModuleList(CameraEncoder(cfg) for _ in cameras)
        self.head = nn.Linear(sum(e.out_features for e in self.encoders), n_out)

    def features(self, imgs: dict[str, Tensor], random: bool, size: tuple[int, int]) -> Tensor:
        feats = [
            enc(crop(imgs[k], size, random), self.temperature) for k, enc in zip(self.cameras, self.encoders)
        ]
        return torch.cat(feats, -1)

    def forward(self, imgs: dict[str, Tensor], random: bool, size: tuple[int, int]) -> Tensor:
        return self.head(self.features(imgs, random, size))


def run(variant: str, data: tuple, steps: int, batch: int, lr: float, crop_size: int) -> dict[str, Any]:
    kind, _, rest = variant.partition(":")
    width, _, temp = rest.partition("@")
    cfg = ModelConfig(vision_encoder=kind, vision_width=int(width or 32))
    (train_x, train_y), (val_x, val_y), (mu, sd) = data
    torch.manual_seed(0)
    model = Locator(cfg, CAMERAS, float(temp or 0.1), train_y.shape[1])
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05)
    gen = torch.Generator().manual_seed(0)
    n = train_y.shape[0]
    size = (crop_size, crop_size)
    t0 = time.perf_counter()
    for _ in range(steps):
        idx = torch.randint(0, n, (batch,), generator=gen)
        pred = model({k: v[idx] for k, v in train_x.items()}, True, size)
        loss = nn.functional.mse_loss(pred, (train_y[idx] - mu) / sd)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    wall = time.perf_counter() - t0
    model.eval()
    pred = features(lambda imgs: model(imgs, False, size), val_x)
    return {
        "variant": variant,
        "train_wall_s": round(wall, 1),
        "frames_per_s": round(steps * batch / wall, 1),
        **errors(pred, data),
    }


def ridge_probe(feats: tuple[Tensor, Tensor], data: tuple, lam: float = 1e-3) -> dict[str, Any]:
    """Held-out errors of a ridge regression from frozen features (train, val) to the targets."""
    (_, train_y), (_, val_y), (mu, sd) = data
    ft, fv = feats
    fm, fs = ft.mean(0), ft.std(0).clamp_min(1e-6)
    a = torch.cat([(ft - fm) / fs, torch.ones(len(ft), 1)], 1).double()
    w = torch.linalg.solve(
        a.T @ a + lam * len(ft) * torch.eye(a.shape[1], dtype=a.dtype), a.T @ ((train_y - mu) / sd).double()
    )
    pred = (torch.cat([(fv - fm) / fs, torch.ones(len(fv), 1)], 1).double() @ w).float()
    return errors(pred, data)


def errors(pred: Tensor, data: tuple) -> dict[str, Any]:
    """RMSE in cm of normalised predictions `pred` for the held-out frames, per target, and the mean predictor's."""
    _, (_, val_y), (mu, sd) = data
    got = pred * sd + mu
    out: dict[str, Any] = {}
    for name in ("cube_pos", "gripper_to_cube"):
        s = TARGETS[name]
        rmse = ((got[:, s] - val_y[:, s]) * 100).pow(2).sum(1).mean().sqrt()
        rmse0 = ((mu[s] - val_y[:, s]) * 100).pow(2).sum(1).mean().sqrt()
        out[name] = {"rmse_cm": round(float(rmse), 2), "mean_predictor_rmse_cm": round(float(rmse0), 2)}

    def yaw_deg(v: Tensor) -> Tensor:  # (N, 2) (cos 4θ, sin 4θ) -> θ mod 90°, in degrees
        return torch.rad2deg(torch.atan2(v[..., 1], v[..., 0]) / 4)

    def gap(a: Tensor, b: Tensor) -> Tensor:  # the smaller angle between two yaws mod 90°
        return torch.remainder(a - b + 45, 90) - 45

    s = TARGETS["yaw"]
    true = yaw_deg(val_y[:, s])
    out["yaw"] = {
        "rmse_deg": round(float(gap(yaw_deg(got[:, s]), true).pow(2).mean().sqrt()), 1),
        "mean_predictor_rmse_deg": round(
            float(gap(yaw_deg(mu[s].expand_as(val_y[:, s])), true).pow(2).mean().sqrt()), 1
        ),
    }
    return out


@torch.no_grad()
def features(encode: Any, imgs: dict[str, Tensor]) -> Tensor:
    """`encode` over `imgs` in chunks of 256 frames, without gradients."""
    n = next(iter(imgs.values())).shape[0]
    return torch.cat([encode({k: v[i : i + 256] for k, v in imgs.items()}) for i in range(0, n, 256)])


def frozen(
    variant: str, data: tuple, path: Path, train_eps: list[int], batch: int, crop_size: int
) -> dict[str, Any]:
    """`random` or `bc:N`: a ridge probe of frozen encoders' features."""
    (train_x, _), (val_x, _), _ = data
    size = (crop_size, crop_size)
    t0 = time.perf_counter()
    if variant == "random":
        torch.manual_seed(0)
        loc = Locator(ModelConfig(), CAMERAS, 0.1, 1)
        encode = lambda imgs: loc.features(imgs, False, size)  # noqa: E731
    else:
        from benchmarks.vision_lift import KEYS
        from sdp.config import TrainConfig
        from sdp.pipeline import run_stage
        from sdp.policy import SparseDiffusionPolicy

        demos = read_demos(path, obs_keys=KEYS)
        demos.episodes = [demos.episodes[e] for e in train_eps]
        policy = SparseDiffusionPolicy(ModelConfig())
        cfg = TrainConfig(steps=int(variant.split(":")[1]), batch_size=batch)
        run_stage(policy, "base", {"lift": demos}, cfg, obs_keys={"lift": KEYS})
        policy.eval()
        vision = policy.denoiser.obs_encoders["lift"].vision
        encode = lambda imgs: vision({k: v[:, None] for k, v in imgs.items()})[:, 0]  # noqa: E731
    feats = (features(encode, train_x), features(encode, val_x))
    return {
        "variant": variant,
        "train_wall_s": round(time.perf_counter() - t0, 1),
        **ridge_probe(feats, data),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--demos", type=Path, required=True, help="lift demos with both cameras (vision_lift.py's)"
    )
    ap.add_argument("--variants", default="cnn:32@0.1", help="kind:width@temperature, comma-separated")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=64, help="frames per step (each through both cameras)")
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--crop", type=int, default=76)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parent / "results" / "vision_locate.json"
    )
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    frames, targets = frames_and_targets(a.demos, CAMERAS)
    eps = list(range(len(frames)))
    val_eps = eps[::10]  # every tenth demo held out: placements the encoder never trained on
    train_eps = [e for e in eps if e % 10]
    train = stack(frames, targets, train_eps)
    val = stack(frames, targets, val_eps)
    mu, sd = train[1].mean(0), train[1].std(0).clamp_min(1e-6)
    rows = []
    data = (train, val, (mu, sd))
    for v in a.variants.split(","):
        if v == "random" or v.startswith("bc:"):
            row = frozen(v, data, a.demos, train_eps, a.batch, a.crop)
        else:
            row = run(v, data, a.steps, a.batch, a.lr, a.crop)
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(
        "\n| encoder | cube position RMSE (cm) | gripper-to-cube RMSE (cm) | cube yaw mod 90° RMSE (°) | frames/s |"
        "\n|---|---|---|---|---|"
    )
    for r in rows:
        c, g, y = r["cube_pos"], r["gripper_to_cube"], r["yaw"]
        print(
            f"| {r['variant']} | {c['rmse_cm']} (mean predictor {c['mean_predictor_rmse_cm']}) | "
            f"{g['rmse_cm']} (mean predictor {g['mean_predictor_rmse_cm']}) | "
            f"{y['rmse_deg']} (mean predictor {y['mean_predictor_rmse_deg']}) | {r.get('frames_per_s', '—')} |"
        )
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(
        json.dumps(
            {
                "benchmark": "vision_locate",
                "cpu_model": cpu_model(),
                "args": {k: str(v) for k, v in vars(a).items()},
                "train_frames": int(train[1].shape[0]),
                "held_out_frames": int(val[1].shape[0]),
                "rows": rows,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
