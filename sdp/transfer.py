"""Warm start for transfer stages: begin a new task from the most similar task the policy knows.

A transfer stage trains only the new task's routers and observation encoder. Started from random
values, the encoder must first rediscover what the frozen trunk expects of its input, and the
routers which experts do what. Both are known already for the tasks the library holds, so a
transfer stage starts from the *source* task:

- the source is the existing task whose observation keys share the most dimensions with the new
  task's (same key, same dimension); ties go to the task added last (its routers see more experts);
- the encoder's columns for the shared keys are the source's, rescaled for the new task's
  normaliser so that the same raw observation gives the same embedding; columns of new keys keep
  their fresh initialisation;
- each layer's router starts from the source's scores for the experts both can choose from;
- cameras both tasks have (same key, frame and crop size) start from the source's camera encoder
  and its columns of the linear map (features are not normalised: nothing to rescale);
- the action normaliser covers the source's action range too, so the frozen head's outputs mean
  the same actions they meant for the source (a range the new demos exceed is widened). A task
  whose action dimension differs from the source's acts through its own action projections
  (sdp/denoiser.py, ActionProjection), which train from their fresh initialisation: its action
  range stays its own. A source of the same other arm (both with own projections of one dimension)
  hands over its projections too;
- a low-rank trunk update (`TaskSpec.trunk_rank`) is the source's when both have one of the same
  rank; otherwise the new task's starts at zero, i.e. as the shared trunk that the source runs;
- FFN adapters (sdp/denoiser.py, FFNAdapter) are the source's when both tasks have them at the same
  width r; otherwise the new task's start at zero output (nothing to copy), and a source with
  trained adapters is then matched only up to what its adapters add.

With identical observation keys (e.g. PickPlaceMilk after PickPlaceCan) the new task starts as the
source's policy; training then only has to learn what differs.
"""

from __future__ import annotations

import torch

from sdp.config import TaskSpec
from sdp.normalizer import Normalizer
from sdp.policy import SparseDiffusionPolicy


def shared_dims(a: TaskSpec, b: TaskSpec) -> int:
    """Observation dimensions two tasks have in common: keys with the same name and dimension
    (a camera counts as one dimension: any shared key beats none)."""
    return sum(d for k, d in a.obs_dims.items() if b.obs_dims.get(k) == d) + len(shared_cameras(a, b))


def shared_cameras(a: TaskSpec, b: TaskSpec) -> list[str]:
    """Camera keys of `a` that `b` has too, with the same frame and crop size."""
    if (a.image_size, a.crop_size) != (b.image_size, b.crop_size):
        return []
    return [k for k in a.cameras if k in b.cameras]


def pick_source(policy: SparseDiffusionPolicy, spec: TaskSpec) -> str | None:
    """The existing task to start `spec` from, or None when no task shares an observation key.

    A task with its own trunk copy (`TaskSpec.own_trunk`) is never a source: its encoder, routers
    and action projections were trained against its own attention and cond_encoder, and a transfer
    task runs the shared trunk, so a copy of them would not start as that task's policy. A task
    with a low-rank trunk update (`TaskSpec.trunk_rank`) is a source only for a task of the same
    rank, which starts from its update too."""
    best, best_dims = None, 0
    for name, other in policy.tasks.items():  # insertion order: later tasks win ties
        if name == spec.name or other.own_trunk or other.trunk_rank not in (0, spec.trunk_rank):
            continue
        dims = shared_dims(spec, other)
        if dims >= best_dims and dims > 0:
            best, best_dims = name, dims
    return best


def _key_slices(spec: TaskSpec) -> dict[str, slice]:
    out, start = {}, 0
    for k, d in spec.obs_dims.items():
        out[k] = slice(start, start + d)
        start += d
    return out


@torch.no_grad()
def warm_start_from(policy: SparseDiffusionPolicy, task: str, source: str) -> None:
    """Initialise `task`'s encoder, routers and action range from `source` (see the module doc).

    Only `task`'s own modules are written; `source` and everything shared are read.
    """
    new_spec, src_spec = policy.tasks[task], policy.tasks[source]
    new_norm, src_norm = policy.normalizers[task], policy.normalizers[source]
    enc, src_enc = policy.denoiser.obs_encoders[task], policy.denoiser.obs_encoders[source]
    # encoder (weight stored in x out): (x s_n + o_n) W_n + b_n = (x s_s + o_s) W_s + b_s on shared rows
    new_cols, src_cols = _key_slices(new_spec), _key_slices(src_spec)
    bias = src_enc.bias.clone()
    for key, cols in src_cols.items():
        if key not in new_cols or new_spec.obs_dims[key] != src_spec.obs_dims[key]:
            continue  # a source key the new task lacks contributes its range's centre (0): nothing
        ncols = new_cols[key]
        ratio = src_norm.obs_scale[cols] / new_norm.obs_scale[ncols]
        w = src_enc.weight[cols] * ratio[:, None]
        enc.weight[ncols] = w
        bias += src_norm.obs_offset[cols] @ src_enc.weight[cols] - new_norm.obs_offset[ncols] @ w
    enc.bias.copy_(bias)
    _warm_start_cameras(policy, task, source)
    # routers: the source's scores for the experts both can route to
    for layer in policy.moe_layers:
        r, s = layer.routers[task], layer.routers[source]
        pos = {e: i for i, e in enumerate(r.candidates)}
        for j, e in enumerate(s.candidates):
            if e in pos:
                r.weight[:, pos[e]] = s.weight[:, j]
    if new_spec.action_dim == src_spec.action_dim:
        widen_action_range(new_norm, src_norm)
        if enc.action is not None and src_enc.action is not None:  # the same other arm: its projections
            enc.action.load_state_dict(src_enc.action.state_dict())
    if (
        enc.adapters is not None
        and src_enc.adapters is not None
        and new_spec.ffn_adapter == src_spec.ffn_adapter
    ):
        enc.adapters.load_state_dict(src_enc.adapters.state_dict())
    if enc.trunk is not None and src_enc.trunk is not None and new_spec.trunk_rank == src_spec.trunk_rank > 0:
        enc.trunk.load_state_dict(src_enc.trunk.state_dict())


def _warm_start_cameras(policy: SparseDiffusionPolicy, task: str, source: str) -> None:
    new_spec, src_spec = policy.tasks[task], policy.tasks[source]
    enc, src_enc = policy.denoiser.obs_encoders[task], policy.denoiser.obs_encoders[source]
    if enc.vision is None or src_enc.vision is None:
        return
    per = enc.vision.feature_dim // len(new_spec.cameras)  # features per camera
    for key in shared_cameras(new_spec, src_spec):
        i, j = new_spec.cameras.index(key), src_spec.cameras.index(key)
        if len(enc.vision.encoders):  # own encoders (not vision_shared)
            enc.vision.encoders[i].load_state_dict(src_enc.vision.encoders[j].state_dict())
        n0, s0 = new_spec.obs_dim + i * per, src_spec.obs_dim + j * per
        enc.weight[n0 : n0 + per] = src_enc.weight[s0 : s0 + per]


@torch.no_grad()
def widen_action_range(norm: Normalizer, other: Normalizer) -> None:
    """Make `norm`'s action range the union of its own and `other`'s (refit scale and offset)."""
    lo = torch.minimum(norm.action_min, other.action_min)
    hi = torch.maximum(norm.action_max, other.action_max)
    scale, offset, lo, hi = Normalizer._fit(torch.stack([lo, hi]))
    norm.action_scale.copy_(scale)
    norm.action_offset.copy_(offset)
    norm.action_min.copy_(lo)
    norm.action_max.copy_(hi)
