"""JSON attributes of robomimic HDF5's `data` group: env_args, action_names and lerobot (see
sdp.data.robomimic), each sized by the file's read Budget before it is read."""

from __future__ import annotations

import json
from typing import Any

import h5py

from sdp.data.hdf5_guard import Budget
from sdp.data.types import DatasetError


def json_attr(data: h5py.Group, name: str, kind: type, budget: Budget) -> Any:
    """data.attrs[name] parsed as JSON of type `kind` (dict or list), or None when absent."""
    if name not in data.attrs:
        return None
    where = f"data.attrs/{name}"
    raw = budget.attr(data, name, where)
    if isinstance(raw, bytes):
        raw = raw.decode("utf-8", "replace")
    try:
        out = json.loads(str(raw))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise DatasetError(f"data.attrs['{name}'] is not valid JSON: {exc}", field=where) from exc
    if not isinstance(out, kind):
        what = "a JSON object" if kind is dict else "a JSON list"
        raise DatasetError(f"data.attrs['{name}'] must be {what}", field=where)
    return out


def check_action_names(names: list[Any], action_dim: int) -> list[str]:
    """One string per action dimension, or DatasetError naming data.attrs/action_names."""
    if not all(isinstance(n, str) for n in names) or len(names) != action_dim:
        raise DatasetError(
            f"action_names must be {action_dim} strings, one per action dimension, got {names!r:.200}",
            field="data.attrs/action_names",
        )
    return list(names)
