"""Policy bundles (one task, offline) and the adapter that drives a policy in the evaluator.

A bundle is a zip of `manifest.json` plus one safetensors blob per artifact, named by its sha256:
exactly what the service would assemble for the task, runnable without the service:

    policy = sdp.load_bundle("lift.sdp.zip")
    actions = policy(obs_history)  # {key: (To, D), camera: (To, H, W, 3) uint8} -> (Ta, Da)
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sdp.artifacts import Artifact, TaskArtifacts, build_policy, task_expert_ids
from sdp.config import ModelConfig, TaskSpec
from sdp.data.types import camera_of, canonicalize_obs
from sdp.moe import RoutingRecord
from sdp.policy import SparseDiffusionPolicy
from sdp.seeding import episode_seed
from sdp.sim.cameras import Cameras

BUNDLE_FORMAT = "sdp-bundle/1"


class TaskPolicy:
    """Wraps (policy, task) in the evaluator's protocol: obs history (To, D) per key -> (Ta, Da).

    Call j of an episode started with `reset(seed)` draws its diffusion noise from the seed
    `episode_seed(seed, j)` (sdp/seeding.py): an episode is reproducible whichever process runs it,
    and a client sending those seeds to `/policy/{task}/act` gets the same actions. `trace` returns
    the router scores of every layer at the last denoising step.
    """

    def __init__(self, policy: SparseDiffusionPolicy, task: str, seed: int = 0):
        self.policy, self.task, self.seed = policy, task, seed
        self.n_obs_steps = policy.cfg.n_obs_steps
        self.reset()

    @property
    def cameras(self) -> Cameras | None:
        """The cameras the evaluator renders for this task (sdp.sim.evaluate), at its frame size with
        sdp's default render options (those `sdp demos generate --cameras` records); None: none."""
        spec = self.policy.tasks[self.task]
        if not spec.cameras:
            return None
        return Cameras(tuple(camera_of(k) for k in spec.cameras), *spec.image_size)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (seed: the episode's seed; default: the policy's own)."""
        self.episode = self.seed if seed is None else seed
        self.calls = 0

    def _batch(self, obs_history: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        obs = canonicalize_obs(obs_history)
        spec = self.policy.tasks[self.task]
        out = {
            k: torch.as_tensor(np.asarray(obs[k], dtype=np.float32))[None] for k in spec.obs_keys if k in obs
        }
        for k in spec.cameras:  # (To, H, W, 3) uint8 frames
            if k in obs:
                out[k] = torch.as_tensor(np.asarray(obs[k], dtype=np.uint8))[None]
        return out

    def __call__(self, obs_history: dict[str, np.ndarray]) -> np.ndarray:
        gen = torch.Generator().manual_seed(episode_seed(self.episode, self.calls))
        self.calls += 1
        actions = self.policy.predict_action(self._batch(obs_history), self.task, generator=gen)
        return actions[0].cpu().numpy()

    def trace(self, obs_history: dict[str, np.ndarray]) -> dict[str, Any]:
        """Expert scores per layer at the final denoising step, for the skills-over-time plot."""
        record = RoutingRecord()
        gen = torch.Generator().manual_seed(0)
        self.policy.predict_action(self._batch(obs_history), self.task, generator=gen, record=record)
        n_layer = len(self.policy.moe_layers)
        last = record.probs[-n_layer:]  # final DDIM step, one (H, C) per layer
        To = self.n_obs_steps
        return {
            "scores": [p[To - 1].tolist() for p in last],  # the token of the first executed action
            "candidates": [layer.routers[self.task].candidates for layer in self.policy.moe_layers],
        }


@dataclass(frozen=True)
class BundleContents:
    model_config: ModelConfig
    trunk: Artifact
    experts: list[Artifact]
    task: TaskArtifacts
    extra: dict[str, Any]


def write_bundle(
    path_or_file: str | Path | io.BytesIO,
    cfg: ModelConfig,
    trunk: Artifact,
    experts: list[Artifact],
    task: TaskArtifacts,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write a task's bundle. Only the experts its router can select are included."""
    need = task_expert_ids(task)
    experts = [e for e in experts if e.meta["id"] in need]
    arts = [trunk, *experts, *task.all()]
    manifest = {
        "format": BUNDLE_FORMAT,
        "model_config": cfg.to_dict(),
        "task": task.spec.to_dict(),
        "artifacts": [{"kind": a.kind, "sha256": a.sha256, "meta": a.meta} for a in arts],
        "extra": extra or {},
    }
    with zipfile.ZipFile(path_or_file, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("manifest.json", json.dumps(manifest, indent=1))
        for a in arts:
            z.writestr(f"blobs/{a.sha256}.safetensors", a.data)


def read_bundle(path_or_file: str | Path | io.BytesIO) -> BundleContents:
    with zipfile.ZipFile(path_or_file) as z:
        manifest = json.loads(z.read("manifest.json"))
        if manifest.get("format") != BUNDLE_FORMAT:
            raise ValueError(f"not an sdp bundle (format {manifest.get('format')!r})")
        arts = [
            Artifact(m["kind"], z.read(f"blobs/{m['sha256']}.safetensors"), m["meta"], m["sha256"])
            for m in manifest["artifacts"]
        ]
    by_kind: dict[str, list[Artifact]] = {}
    for a in arts:
        by_kind.setdefault(a.kind, []).append(a)
    spec = TaskSpec.from_dict(manifest["task"])
    task = TaskArtifacts(spec, by_kind["router"][0], by_kind["obs_encoder"][0], by_kind["normalizer"][0])
    return BundleContents(
        ModelConfig.from_dict(manifest["model_config"]),
        by_kind["trunk"][0],
        by_kind.get("expert", []),
        task,
        manifest.get("extra", {}),
    )


def load_bundle(path_or_file: str | Path | io.BytesIO, seed: int = 0) -> TaskPolicy:
    """Load a bundle (every blob's sha256 is checked) as a ready-to-run TaskPolicy."""
    b = read_bundle(path_or_file)
    policy = build_policy(b.model_config, b.trunk, b.experts, [b.task])
    return TaskPolicy(policy, b.task.spec.name, seed)
