"""A LeRobotDataset's `meta/info.json`: its version, fps, features and path templates, checked.

Features map to the project's keys (`default_key`):
- `action` -> the actions; `next.reward` / `next.done` -> rewards / dones;
- a camera (dtype `video` or `image`): `observation.images.<cam>` (or `observation.image.<cam>`)
  -> `<cam>_image`, any other name -> the name with dots as underscores, plus `_image` unless it
  ends so (`observation.image` -> `observation_image`);
- any other numeric `observation.*` feature of shape (D,) -> a low-dim obs key of the same name
  (`observation.state`);
- the bookkeeping columns (timestamp, frame_index, episode_index, index, task_index) and anything
  else are not observations.
A user mapping {LeRobot name: key} overrides this: `actions` names the action feature, an empty
key drops a feature. A dataset this project exported maps back to its own keys (`sdp_hint`).

Every problem is a DatasetError whose field is `meta/info.json:<path in the JSON>`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sdp.data.types import IMAGE_SUFFIX, DatasetError

INFO = "meta/info.json"
V3, V21 = "v3.0", "v2.1"
VERSIONS = {"v3.0": V3, "v2.1": V21, "v2.0": V21}  # v2.0 has v2.1's layout (older stats only)
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
ACTIONS, REWARDS, DONES = "actions", "rewards", "dones"  # internal targets that are not obs keys
NUMERIC = {
    "bool",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "uint16",
    "uint32",
    "float16",
    "float32",
    "float64",
}
CAMERA_PREFIXES = ("observation.images.", "observation.image.")
MAX_INFO_BYTES = 16 << 20  # an info.json larger than this is not a real one


@dataclass(frozen=True)
class Feature:
    """One entry of info.json's `features`."""

    name: str
    dtype: str  # float32, int64, bool, string, image, video, ...
    shape: tuple[int, ...]
    names: list[str] | None = None  # one per element of a 1-D feature, when the dataset gives them
    info: dict[str, Any] = field(default_factory=dict)  # a video's codec, pix_fmt, fps

    @property
    def is_camera(self) -> bool:
        return self.dtype in ("video", "image")

    @property
    def is_numeric(self) -> bool:
        return self.dtype in NUMERIC

    def frame_hw(self) -> tuple[int, int] | None:
        """(H, W) of a camera feature from its shape and names ((H, W, C) or (C, H, W)), if given."""
        if len(self.shape) != 3:
            return None
        names = [str(n).lower() for n in (self.names or [])]
        if names[:1] in (["channel"], ["channels"]) or (not names and self.shape[0] in (1, 3, 4)):
            return self.shape[1], self.shape[2]
        return self.shape[0], self.shape[1]


@dataclass(frozen=True)
class Info:
    root: Path
    version: str  # V3 or V21
    fps: float
    features: dict[str, Feature]
    data_path: str  # a template, e.g. data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet
    video_path: str | None
    chunks_size: int
    robot_type: str | None
    raw: dict[str, Any]  # the whole info.json

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.dtype == "video"]


def _where(path: str) -> str:
    return f"{INFO}:{path}"


def read_info(root: Path) -> Info:
    """Parse and check meta/info.json of the dataset folder `root`."""
    path = root / INFO
    if not path.is_file():
        raise DatasetError(
            f"{INFO} is missing: not a LeRobotDataset folder (expected meta/info.json, data/, videos/)",
            field=INFO,
        )
    if path.stat().st_size > MAX_INFO_BYTES:
        raise DatasetError(f"{INFO} is larger than {MAX_INFO_BYTES >> 20} MiB", field=INFO)
    try:
        raw = json.loads(path.read_text("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise DatasetError(f"{INFO} is not valid JSON: {exc}", field=INFO) from exc
    if not isinstance(raw, dict):
        raise DatasetError(f"{INFO} must hold a JSON object", field=INFO)
    version = raw.get("codebase_version")
    if version not in VERSIONS:
        raise DatasetError(
            f"codebase_version {version!r} is not supported: expected one of {sorted(VERSIONS)}",
            field=_where("codebase_version"),
        )
    fps = raw.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0:
        raise DatasetError(f"fps must be a positive number, got {fps!r}", field=_where("fps"))
    feats = raw.get("features")
    if not isinstance(feats, dict) or not feats:
        raise DatasetError("features must be a non-empty JSON object", field=_where("features"))
    data_path = raw.get("data_path")
    if not isinstance(data_path, str) or not data_path:
        raise DatasetError("data_path must be a path template", field=_where("data_path"))
    video_path = raw.get("video_path")
    features = {str(k): _feature(str(k), v) for k, v in feats.items()}
    if any(f.dtype == "video" for f in features.values()) and not isinstance(video_path, str):
        raise DatasetError("the dataset has video features but no video_path", field=_where("video_path"))
    chunks = raw.get("chunks_size", 1000)
    if isinstance(chunks, bool) or not isinstance(chunks, int) or chunks < 1:
        raise DatasetError(
            f"chunks_size must be a positive integer, got {chunks!r}", field=_where("chunks_size")
        )
    robot = raw.get("robot_type")
    return Info(
        root=root,
        version=VERSIONS[version],
        fps=float(fps),
        features=features,
        data_path=data_path,
        video_path=video_path if isinstance(video_path, str) else None,
        chunks_size=chunks,
        robot_type=robot if isinstance(robot, str) else None,
        raw=raw,
    )


def _feature(name: str, spec: Any) -> Feature:
    where = f"features.{name}"
    if not isinstance(spec, dict):
        raise DatasetError(f"feature {name!r} must be a JSON object", field=_where(where))
    dtype = spec.get("dtype")
    if not isinstance(dtype, str):
        raise DatasetError(f"feature {name!r} has no dtype", field=_where(f"{where}.dtype"))
    shape = spec.get("shape", [1])
    if not isinstance(shape, list) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
    ):
        raise DatasetError(
            f"feature {name!r} shape must be a list of sizes, got {shape!r:.100}",
            field=_where(f"{where}.shape"),
        )
    info = spec.get("info") or spec.get("video_info") or {}
    return Feature(
        name, dtype, tuple(shape), _names(spec.get("names")), info if isinstance(info, dict) else {}
    )


def _names(raw: Any) -> list[str] | None:
    """`names` is a list, or (older datasets) {"motors": [...]}: one list of strings, or None."""
    if isinstance(raw, dict) and len(raw) == 1:
        raw = next(iter(raw.values()))
    if isinstance(raw, list) and all(isinstance(n, str) for n in raw):
        return list(raw)
    return None


def default_key(feature: Feature) -> str | None:
    """The project's key for a feature, or None when it is not read (see the module docstring)."""
    name = feature.name
    if name == "action":
        return ACTIONS
    if name == "next.reward":
        return REWARDS
    if name == "next.done":
        return DONES
    if feature.is_camera:
        return camera_key(name)
    if name.startswith("observation.") and feature.is_numeric and len(feature.shape) == 1:
        return name
    return None


def camera_key(name: str) -> str:
    """`observation.images.front` -> `front_image`; `observation.image` -> `observation_image`."""
    for prefix in CAMERA_PREFIXES:
        if name.startswith(prefix) and len(name) > len(prefix):
            name = name[len(prefix) :]
            break
    key = name.replace(".", "_")
    return key if key.endswith(IMAGE_SUFFIX) else key + IMAGE_SUFFIX


def key_plan(info: Info, key_map: dict[str, str] | None = None) -> dict[str, str]:
    """{LeRobot feature name: internal key} of the features to read, after the user's mapping (a
    feature whose default key the user gives to another one is not read).

    Refuses a mapping that names no feature, two features mapped to one key, a camera key that is
    not `<camera>_image`, and a dataset without actions."""
    hint = sdp_hint(info).get("keys")
    given = dict(key_map or {})
    key_map = {**(hint if isinstance(hint, dict) else {}), **given}
    key_map = {str(k): str(v) for k, v in key_map.items() if k in info.features or k in given}
    for name in key_map:
        if name not in info.features:
            raise DatasetError(
                f"the key mapping names {name!r}, which is not a feature of the dataset "
                f"(it has {sorted(info.features)})",
                field=f"keys.{name}",
            )
    plan: dict[str, str] = {}
    taken = {k for n, k in given.items() if k}  # a default key the user gave to another feature yields
    for name, feat in info.features.items():
        key = key_map[name] if name in key_map else default_key(feat)
        if not key or name in BOOKKEEPING or (name not in given and key in taken):
            continue
        if feat.is_camera != key.endswith(IMAGE_SUFFIX) and key not in (ACTIONS, REWARDS, DONES):
            what = "a camera, so its key must end in _image" if feat.is_camera else "not a camera"
            raise DatasetError(f"feature {name!r} is {what} (mapped to {key!r})", field=f"keys.{name}")
        if "/" in key or (feat.is_camera and "." in key):  # an HDF5 path separator; a camera module name
            bad = "'/'" if "/" in key else "'.' (a camera key)"
            raise DatasetError(f"key {key!r} may not contain {bad}", field=f"keys.{name}")
        if not feat.is_camera and not feat.is_numeric:
            raise DatasetError(
                f"feature {name!r} has dtype {feat.dtype!r}: only numbers, images and videos can be read",
                field=f"keys.{name}",
            )
        plan[name] = key
    seen: dict[str, str] = {}
    for name, key in plan.items():
        if key in seen:
            raise DatasetError(
                f"features {seen[key]!r} and {name!r} both map to {key!r}", field=f"keys.{name}"
            )
        seen[key] = name
    if ACTIONS not in seen:
        raise DatasetError(
            "the dataset has no `action` feature (map another feature to `actions`)",
            field=_where("features.action"),
        )
    return plan


def sdp_hint(info: Info) -> dict[str, Any]:
    """info.json's `sdp` entry, written by this project's exporter: {"keys": {LeRobot name: key},
    "env_args": {...}}, so that an exported dataset imports with its own keys and env. {} if none."""
    hint = info.raw.get("sdp")
    return hint if isinstance(hint, dict) else {}


def lerobot_home() -> Path:
    """$HF_LEROBOT_HOME, else $HF_HOME/lerobot, else ~/.cache/huggingface/lerobot (LeRobot's own rule)."""
    if os.environ.get("HF_LEROBOT_HOME"):
        return Path(os.environ["HF_LEROBOT_HOME"]).expanduser()
    hf_home = os.environ.get("HF_HOME")
    return (Path(hf_home).expanduser() if hf_home else Path.home() / ".cache" / "huggingface") / "lerobot"


def resolve_root(source: str | os.PathLike[str]) -> Path:
    """A dataset folder, or a repo id (`user/name`) meaning $HF_LEROBOT_HOME/<repo_id>. Nothing is
    downloaded: a repo id must already be there."""
    path = Path(source).expanduser()
    if path.is_dir():
        return path
    text = os.fspath(source)
    cached = lerobot_home() / text
    if not path.is_absolute() and ".." not in Path(text).parts and cached.is_dir():
        return cached
    raise DatasetError(
        f"{text!r} is neither a dataset folder nor a repo id under {lerobot_home()} "
        "(HF_LEROBOT_HOME); nothing is downloaded",
        field="source",
    )
