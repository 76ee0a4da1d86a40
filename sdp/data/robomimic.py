"""robomimic-format HDF5: write, and read with validation.

Layout (robomimic's):

    data                        attrs: total (samples), env_args (JSON: env_name, env_version, type,
                                       env_kwargs with the controller configs)
    data/demo_i                 attrs: num_samples, model_file (MuJoCo XML of the states, optional)
    data/demo_i/obs/<key>       (T, D) float32, canonical key names (`object`, not `object-state`)
    data/demo_i/obs/<cam>_image (T, H, W, 3) uint8 camera frames, upright, one frame per chunk,
                                gzip (sdp.data.images)
    data/demo_i/actions         (T, Da) float32
    data/demo_i/rewards         (T,)   float64
    data/demo_i/dones           (T,)   int64
    data/demo_i/states          (T, S) float64 flattened MuJoCo states [time, qpos, qvel]
    mask/train, mask/valid      demo names as bytes

Raw robosuite files (states and actions only) are converted to this layout by
sdp.data.robosuite_raw.convert_raw.

Nothing here unpickles anything: env_args are JSON and every array is a plain dataset. The reader is
safe for untrusted uploads (see `read_demos` and sdp.data.hdf5_guard).
"""

from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import IO, Any

import h5py
import numpy as np

from sdp.data.hdf5_guard import Budget, check_tree, dataset, read_numeric, shape_of
from sdp.data.hdf5_json import check_action_names, json_attr
from sdp.data.images import (
    ImageMode,
    check_episode_frames,
    check_same_cameras,
    load_frames,
    plan_frames,
    write_frames,
)
from sdp.data.types import DatasetError, DemoSet, Episode, canonical_obs_key, is_image_key

PathOrFile = str | os.PathLike[str] | IO[bytes]
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


# -- writing -----------------------------------------------------------------------------------------


def write_demos(
    path: str | os.PathLike[str] | IO[bytes], demos: DemoSet, valid_fraction: float = 0.1, seed: int = 0
) -> None:
    """Write a DemoSet as robomimic HDF5. Demos are named demo_0.. in order (their `name` is ignored).

    If `demos.masks` is empty, a random `valid_fraction` of the demos (at least one when there are
    two or more) goes to mask/valid and the rest to mask/train; otherwise the given masks are
    written, with names mapped to the written ones.
    """
    if not 0.0 <= valid_fraction < 1.0:
        raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction}")
    if not demos.episodes:
        raise DatasetError("no episodes to write", field="data")
    for i, ep in enumerate(demos.episodes):
        _check_episode(ep, f"episodes[{i}]")
    names = [f"demo_{i}" for i in range(len(demos.episodes))]
    renamed = {ep.name: n for ep, n in zip(demos.episodes, names, strict=True) if ep.name}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = int(demos.n_samples)
        data.attrs["env_args"] = json.dumps(demos.env_args)
        if demos.action_names is not None:
            data.attrs["action_names"] = json.dumps(check_action_names(demos.action_names, demos.action_dim))
        if demos.lerobot is not None:
            data.attrs["lerobot"] = json.dumps(demos.lerobot)
        for name, ep in zip(names, demos.episodes, strict=True):
            g = data.create_group(name)
            g.attrs["num_samples"] = len(ep)
            obs = g.create_group("obs")
            for key, arr in ep.obs.items():
                obs.create_dataset(canonical_obs_key(key), data=_as_2d(arr, np.float32))
            for key, frames in ep.images.items():
                write_frames(obs, key, np.asarray(frames))
            if ep.model_file is not None:
                g.attrs["model_file"] = ep.model_file
            g.create_dataset("actions", data=np.asarray(ep.actions, dtype=np.float32))
            t = len(ep)
            rewards = np.zeros(t) if ep.rewards is None else ep.rewards
            dones = np.zeros(t) if ep.dones is None else ep.dones
            g.create_dataset("rewards", data=np.asarray(rewards, dtype=np.float64).reshape(t))
            g.create_dataset("dones", data=np.asarray(dones, dtype=np.int64).reshape(t))
            if ep.states is not None:
                g.create_dataset("states", data=np.asarray(ep.states, dtype=np.float64))
        if demos.masks:
            masks = {k: [renamed.get(n, n) for n in v] for k, v in demos.masks.items()}
        else:
            masks = split_train_valid(names, valid_fraction, seed)
        mask = f.create_group("mask")
        for key, members in masks.items():
            mask.create_dataset(key, data=np.array(members, dtype="S"))


def split_train_valid(names: list[str], valid_fraction: float, seed: int = 0) -> dict[str, list[str]]:
    """robomimic-style random split: {"train": [...], "valid": [...]}, each in file order."""
    n = len(names)
    n_valid = 0 if valid_fraction <= 0 or n < 2 else min(n - 1, max(1, round(valid_fraction * n)))
    valid = set(np.random.default_rng(seed).permutation(n)[:n_valid].tolist())
    return {
        "train": [m for i, m in enumerate(names) if i not in valid],
        "valid": [m for i, m in enumerate(names) if i in valid],
    }


# -- reading -----------------------------------------------------------------------------------------


def read_demos(
    path_or_fileobj: PathOrFile,
    obs_keys: Iterable[str] | None = None,
    action_dim: int | None = None,
    *,
    max_bytes: int | None = None,
    images: ImageMode = "skip",
) -> DemoSet:
    """Read and validate a robomimic HDF5 file (a path or a binary file object).

    `obs_keys` (canonical or alias names) selects observations; all of them must be in every demo.
    None reads every low-dimensional key. With `action_dim`, every demo's actions must have it.
    Raises DatasetError naming the offending field for any malformed content.

    Camera keys (`<camera>_image`, sdp.data.images) go to `Episode.images`, not `obs`. Those named in
    `obs_keys` are read. With `obs_keys` None, every camera key in the file is checked from its
    metadata and, by `images`: "skip" (the default) reads none of its frames, "read" reads them all,
    "scan" reads each chunk once and drops it (what the upload validator does: every frame is proved
    to decompress, in the memory of one). `DemoSet.image_shapes` lists the checked ones either way.

    Safe for untrusted files: nothing outside the file is read (links, external raw storage and
    virtual datasets are refused, see sdp.data.hdf5_guard), only numeric arrays are read, and every
    shape, dtype and count is checked before any array is. With `max_bytes`, the arrays and
    attributes read from the file may take at most that many bytes in all (sized before reading).
    """
    wanted = None if obs_keys is None else [canonical_obs_key(k) for k in obs_keys]
    budget = Budget(max_bytes)
    with open_hdf5(path_or_fileobj) as f:
        data = data_group(f)
        names = demo_names(data)
        if not names:
            raise DatasetError("the data group holds no demonstrations (no data/demo_* groups)", field="data")
        if "total" in data.attrs:
            budget.count(data, "total", "data.attrs/total")
        plans = [_plan_episode(data, n, wanted, action_dim, budget, images) for n in names]
        _check_alike(plans)
        env_args = json_attr(data, "env_args", dict, budget) or {}
        names = json_attr(data, "action_names", list, budget)
        action_names = None if names is None else check_action_names(names, plans[0].action_dim)
        lerobot = json_attr(data, "lerobot", dict, budget)
        masks = _masks(f, budget)
        episodes = [_load(p) for p in plans]
    return DemoSet(
        episodes=episodes,
        env_args=env_args,
        masks=masks,
        image_shapes=plans[0].image_shapes,
        action_names=action_names,
        lerobot=lerobot,
    )


def demo_names(data: h5py.Group) -> list[str]:
    """The demo groups of `data`, in numeric order (demo_2 before demo_10)."""
    names = [k for k in data if k.startswith("demo") and isinstance(data[k], h5py.Group)]
    return sorted(names, key=lambda n: (int(m.group()) if (m := re.search(r"\d+", n)) else -1, n))


def open_hdf5(src: PathOrFile) -> h5py.File:
    """Open an HDF5 file for reading, refusing what is not one and anything in it that points
    outside it (sdp.data.hdf5_guard.check_tree). Raises DatasetError with field "file" or the path."""
    if isinstance(src, str | os.PathLike):
        if not os.path.exists(src):
            raise DatasetError(f"no such file: {os.fspath(src)}", field="file")
        try:
            size = os.path.getsize(src)
            with open(src, "rb") as fh:
                head = fh.read(8)
        except OSError as exc:
            raise DatasetError(f"cannot read {os.fspath(src)}: {exc.strerror or exc}", field="file") from exc
    else:
        pos = src.tell()
        src.seek(0, io.SEEK_END)
        size = src.tell() - pos
        src.seek(pos)
        head = src.read(8)
        src.seek(pos)
    if size == 0:
        raise DatasetError("the file is empty (0 bytes): expected a robomimic HDF5 file", field="file")
    if head != HDF5_SIGNATURE:
        raise DatasetError("not an HDF5 file: expected a robomimic HDF5 file (.hdf5)", field="file")
    try:
        f = h5py.File(src, "r")
    except (OSError, ValueError) as exc:
        raise DatasetError(f"unreadable HDF5 file: {exc}", field="file") from exc
    try:
        check_tree(f)
    except BaseException:
        f.close()
        raise
    return f


def data_group(f: h5py.File) -> h5py.Group:
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        raise DatasetError(
            "no 'data' group: expected robomimic layout data/demo_i/{obs,actions}", field="data"
        )
    return f["data"]


@dataclass
class _Planned:
    """One demo, checked from its metadata alone: what to read, and as what."""

    name: str
    t: int
    actions: h5py.Dataset
    obs: dict[str, h5py.Dataset] = field(default_factory=dict)  # canonical key -> dataset
    extras: dict[str, h5py.Dataset] = field(default_factory=dict)  # rewards / dones / states
    obs_dims: dict[str, int] = field(default_factory=dict)
    action_dim: int = 0
    images: dict[str, tuple[h5py.Dataset, ImageMode]] = field(default_factory=dict)  # camera key -> how
    image_shapes: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # camera key -> (H, W, 3)
    model_file: str | None = None


EXTRAS = {"rewards": np.float64, "dones": np.int64, "states": np.float64}  # read as these dtypes


def _plan_episode(
    data: h5py.Group,
    name: str,
    wanted: list[str] | None,
    action_dim: int | None,
    budget: Budget,
    images: ImageMode = "skip",
) -> _Planned:
    g = data[name]
    where = f"data/{name}"
    if "actions" not in g:
        raise DatasetError(f"{name} has no actions", field=f"{where}/actions")
    if "obs" not in g or not isinstance(g["obs"], h5py.Group):
        hint = (
            " (states and actions only: a raw robosuite file; convert it with "
            "sdp.data.robosuite_raw.convert_raw)"
            if "states" in g
            else ""
        )
        raise DatasetError(f"{name} has no obs group{hint}", field=f"{where}/obs")
    actions = dataset(g, "actions", f"{where}/actions")
    shape = shape_of(actions, f"{where}/actions")
    if len(shape) not in (1, 2):
        raise DatasetError(f"{name}/actions must be (T, Da), got shape {shape}", field=f"{where}/actions")
    t, da = shape[0], shape[1] if len(shape) == 2 else 1
    if t == 0:
        raise DatasetError(f"{name} is empty (0 steps)", field=f"{where}/actions")
    if action_dim is not None and da != action_dim:
        raise DatasetError(
            f"{name}/actions has dimension {da}, expected {action_dim}", field=f"{where}/actions"
        )
    budget.reserve(actions, f"{where}/actions", np.float32)
    if "num_samples" in g.attrs:
        n = budget.count(g, "num_samples", f"{where}.attrs/num_samples")
        if n != t:
            raise DatasetError(
                f"{name} says num_samples={n} but has {t} actions", field=f"{where}.attrs/num_samples"
            )
    plan = _Planned(name=name, t=t, actions=actions, action_dim=da)
    _plan_obs(plan, g["obs"], where, wanted, budget, images)
    if "model_file" in g.attrs:
        raw = budget.attr(g, "model_file", f"{where}.attrs/model_file")
        if isinstance(raw, bytes):
            raw = raw.decode("utf-8", "replace")
        if not isinstance(raw, str):
            raise DatasetError(
                f"{name}.attrs['model_file'] must be the model's XML text", field=f"{where}.attrs/model_file"
            )
        plan.model_file = raw
    for key, dtype in EXTRAS.items():
        if key not in g:
            continue
        ds = dataset(g, key, f"{where}/{key}")
        shape = shape_of(ds, f"{where}/{key}")
        if shape[:1] != (t,):
            raise DatasetError(
                f"{name}/{key} has {shape[0] if shape else 0} rows, actions have {t}", field=f"{where}/{key}"
            )
        budget.reserve(ds, f"{where}/{key}", dtype)
        plan.extras[key] = ds
    return plan


def _plan_obs(
    plan: _Planned,
    group: h5py.Group,
    where: str,
    wanted: list[str] | None,
    budget: Budget,
    images: ImageMode = "skip",
) -> None:
    present = {canonical_obs_key(k): k for k in reversed(list(group.keys()))}  # canonical -> stored
    if wanted is None:  # every low-dimensional array and every camera key; nested groups are not read
        datasets = [k for k, stored in present.items() if isinstance(group[stored], h5py.Dataset)]
        keys = sorted(k for k in datasets if not is_image_key(k) and group[present[k]].ndim <= 2)
        cameras = {k: images for k in sorted(datasets) if is_image_key(k)}
    else:
        for key in wanted:
            if key not in present:
                raise DatasetError(
                    f"obs key {key!r} is missing (the file has {sorted(present)})", field=f"{where}/obs/{key}"
                )
        keys = [k for k in wanted if not is_image_key(k)]
        cameras = {k: "read" for k in wanted if is_image_key(k)}
    for key, mode in cameras.items():
        ds, hw3 = plan_frames(group, present[key], plan.t, f"{where}/obs/{key}")
        if mode != "skip":
            budget.charge(f"{where}/obs/{key}", shape_of(ds, f"{where}/obs/{key}"), 1)
        plan.images[key] = (ds, mode)
        plan.image_shapes[key] = hw3
    for key in keys:
        ds = dataset(group, present[key], f"{where}/obs/{key}")
        shape = shape_of(ds, f"{where}/obs/{key}")
        if len(shape) > 2:
            raise DatasetError(
                f"obs {key!r} is not low-dimensional (shape {shape})", field=f"{where}/obs/{key}"
            )
        if not shape:
            raise DatasetError(f"obs {key!r} must be (T, D), got a scalar", field=f"{where}/obs/{key}")
        if shape[0] != plan.t:
            raise DatasetError(
                f"obs {key!r} has {shape[0]} steps but actions have {plan.t}", field=f"{where}/obs/{key}"
            )
        budget.reserve(ds, f"{where}/obs/{key}", np.float32)
        plan.obs[key] = ds
        plan.obs_dims[key] = shape[1] if len(shape) == 2 else 1


def _check_alike(plans: list[_Planned]) -> None:
    """Every demo has the same obs keys and dims and the same action dim as the first."""
    first = plans[0]
    for p in plans[1:]:
        for key, dim in p.obs_dims.items():
            if key in first.obs_dims and dim != first.obs_dims[key]:
                raise DatasetError(
                    f"obs {key!r} has {dim} dims in {p.name} but {first.obs_dims[key]} in {first.name}",
                    field=f"data/{p.name}/obs/{key}",
                )
        if set(p.obs_dims) != set(first.obs_dims):
            missing = sorted(set(first.obs_dims) ^ set(p.obs_dims))
            raise DatasetError(
                f"{p.name} and {first.name} have different obs keys ({missing})", field=f"data/{p.name}/obs"
            )
        check_same_cameras(p.name, p.image_shapes, first.name, first.image_shapes)
        if p.action_dim != first.action_dim:
            raise DatasetError(
                f"{p.name} has {p.action_dim}-dim actions, {first.name} {first.action_dim}-dim",
                field=f"data/{p.name}/actions",
            )


def _load(plan: _Planned) -> Episode:
    """Read what `_plan_episode` checked and sized, and check the values."""
    where = f"data/{plan.name}"
    actions = _as_2d(read_numeric(plan.actions, f"{where}/actions", np.float32), np.float32)
    check_finite(actions, f"{where}/actions")
    obs: dict[str, np.ndarray] = {}
    for key, ds in plan.obs.items():
        arr = _as_2d(read_numeric(ds, f"{where}/obs/{key}", np.float32), np.float32)
        check_finite(arr, f"{where}/obs/{key}")
        obs[key] = arr
    frames: dict[str, np.ndarray] = {}
    for key, (ds, mode) in plan.images.items():
        arr = load_frames(ds, f"{where}/obs/{key}", mode)
        if arr is not None:
            frames[key] = arr
    extras: dict[str, np.ndarray | None] = dict.fromkeys(EXTRAS)
    for key, ds in plan.extras.items():
        arr = read_numeric(ds, f"{where}/{key}", EXTRAS[key])
        if key != "dones":
            check_finite(arr, f"{where}/{key}")
        extras[key] = arr
    return Episode(
        obs=obs, actions=actions, name=plan.name, images=frames, model_file=plan.model_file, **extras
    )


def _masks(f: h5py.File, budget: Budget) -> dict[str, list[str]]:
    if "mask" not in f or not isinstance(f["mask"], h5py.Group):
        return {}
    return {key: budget.strings(dataset(f["mask"], key, f"mask/{key}"), f"mask/{key}") for key in f["mask"]}


def _as_2d(arr: Any, dtype: Any) -> np.ndarray:
    a = np.asarray(arr, dtype=dtype)
    return a[:, None] if a.ndim == 1 else a.reshape(a.shape[0], -1) if a.ndim > 2 else a


def check_finite(arr: np.ndarray, field: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise DatasetError(f"{field} contains {bad} NaN or infinite values", field=field)


def _check_episode(ep: Episode, where: str) -> None:
    t = len(ep)
    if t == 0:
        raise DatasetError(f"{where} is empty", field=f"{where}.actions")
    check_episode_frames(ep.images, ep.obs, t, where)
    for key, arr in ep.obs.items():
        if np.asarray(arr).shape[0] != t:
            raise DatasetError(
                f"{where} obs {key!r} has {np.asarray(arr).shape[0]} steps, actions {t}",
                field=f"{where}.obs.{key}",
            )
    for key in ("rewards", "dones", "states"):
        arr = getattr(ep, key)
        if arr is not None and np.asarray(arr).shape[0] != t:
            raise DatasetError(
                f"{where}.{key} has {np.asarray(arr).shape[0]} rows, actions {t}", field=f"{where}.{key}"
            )
