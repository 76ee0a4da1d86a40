"""A Python client for the sdp service's HTTP API (httpx and numpy only: it runs on any robot).

    from sdp.client import Client

    sdp = Client("http://127.0.0.1:8000")          # or SDP_URL / SDP_TOKEN from the environment
    job = sdp.learn("lift", "lift.hdf5")            # uploads the file, queues the stage
    job = sdp.job(job["job_id"], wait=True, progress=print)
    actions = sdp.act("lift", obs_history, seed=0)  # {key: (To, D) or (D,)} -> (Ta, Da)

Camera keys take uint8 frames, (To, H, W, 3) or one frame (H, W, 3): they travel as raw bytes with
their shape (`{"shape", "data": base64}`, lossless and compact); a string or a list of strings is
sent as given (base64 PNG or JPEG frames).

Every API error raises `APIError(status, detail, field)`, whose message is one line
(`422 obs['object']: ...`); a service that cannot be reached raises `ServiceUnreachable`, naming the
URL. Both are `ClientError`s.
"""

from __future__ import annotations

import base64
import contextlib
import os
import re
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import httpx
import numpy as np

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT_S = 60.0  # per request; an upload of a large dataset gets `upload_timeout`
TERMINAL_STATUSES = ("succeeded", "failed", "cancelled")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")

__all__ = [
    "DEFAULT_URL",
    "APIError",
    "Client",
    "ClientError",
    "ServiceUnreachable",
    "TERMINAL_STATUSES",
    "wire_obs",
]


class ClientError(Exception):
    """Base of the client's errors; `str(e)` is one line a person can act on."""


class APIError(ClientError):
    """The service answered with an error: `status` (HTTP code), `detail` (what was wrong and what
    was expected) and `field` (the offending input, e.g. `obs.object`, or None)."""

    def __init__(self, status: int, detail: str, field: str | None = None, body: Any = None):
        self.status, self.detail, self.field, self.body = int(status), str(detail), field, body
        super().__init__(self._message())

    def _message(self) -> str:
        detail = " ".join(self.detail.split())  # one line, whatever the server sent
        if self.status == 422 and self.field and not _mentions(detail, self.field):  # bad input: name it
            detail = f"{self.field}: {detail}"
        return f"{self.status} {detail}"


class ServiceUnreachable(ClientError, ConnectionError):
    """No HTTP answer at all: the service is down, the URL is wrong, or the network is."""

    def __init__(self, url: str, reason: str):
        self.url, self.reason = url, reason
        super().__init__(
            f"cannot reach the sdp service at {url}: {reason} "
            "(is `sdp serve` running there? set --url or SDP_URL)"
        )


def _mentions(detail: str, field: str) -> bool:
    """Does the detail already name the field (`obs.object` is named by `obs['object']` too)?"""
    last = field.split(".")[-1]
    return field in detail or f"'{last}'" in detail or detail.startswith(f"{last}:")


ProgressFn = Callable[[dict[str, Any]], None]


class Client:
    """A connection to one sdp service. Reuses one HTTP connection; `with Client() as c:` closes it.

    `url` defaults to $SDP_URL, else http://127.0.0.1:8000. `token` (default $SDP_TOKEN) is sent as
    `Authorization: Bearer <token>`; the service needs one for mutating calls when SDP_API_TOKENS is
    set on it. `timeout` is per request, in seconds.
    """

    def __init__(
        self,
        url: str | None = None,
        token: str | None = None,
        timeout: float = DEFAULT_TIMEOUT_S,
        upload_timeout: float = 3600.0,
        transport: httpx.BaseTransport | None = None,
    ):
        self.url = (url or os.environ.get("SDP_URL") or DEFAULT_URL).rstrip("/")
        token = token if token is not None else os.environ.get("SDP_TOKEN")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.upload_timeout = upload_timeout
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout, transport=transport)

    # -- plumbing --------------------------------------------------------------------------------

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One HTTP call; raises APIError on a 4xx/5xx and ServiceUnreachable when nothing answers."""
        try:
            response = self._http.request(method, path, **kwargs)
        except httpx.TimeoutException as e:
            raise ServiceUnreachable(self.url, f"no answer in time ({type(e).__name__})") from e
        except httpx.TransportError as e:
            raise ServiceUnreachable(self.url, str(e) or type(e).__name__) from e
        if response.status_code >= 400:
            raise _api_error(response)
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()

    # -- health ----------------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """GET /healthz: the service is up."""
        return self._json("GET", "/healthz")

    def ready(self) -> dict[str, Any]:
        """GET /readyz: the database and the broker answer (APIError 503 if not)."""
        return self._json("GET", "/readyz")

    # -- datasets and learning -------------------------------------------------------------------

    def upload_dataset(self, path: str | os.PathLike[str]) -> dict[str, Any]:
        """Upload a robomimic HDF5 file. Returns {"id": sha256, "n_demos", "n_samples", "obs_keys",
        "action_dim"}. Uploading the same file twice gives the same id."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"dataset file {path} does not exist")
        with path.open("rb") as fh:
            files = {"file": (path.name, fh, "application/x-hdf5")}
            return self._json("POST", "/datasets", files=files, timeout=self.upload_timeout)

    def learn(
        self,
        task: str,
        dataset: str | os.PathLike[str],
        mode: str = "auto",
        steps: int | None = None,
        obs_keys: list[str] | None = None,
        env: str | None = None,
        evaluate_episodes: int | None = None,
        eval_every: int | None = None,
        eval_episodes: int | None = None,
        eval_max_steps: int | None = None,
        eval_seed: int = 0,
        new_experts: int | None = None,
        adapters: bool | None = None,
        own_trunk: bool = False,
        trunk_rank: int | None = None,
        random_crop: bool | None = None,
    ) -> dict[str, Any]:
        """Queue a learning stage for `task`. `eval_every` (steps) records the stage's success curve,
        `eval_episodes` per point, each capped at `eval_max_steps` env steps, on
        `eval_seed`'s episodes. `dataset` is a local HDF5 path (uploaded first) or the
        id of an uploaded dataset. `mode`: auto (base on an empty registry, else continual),
        continual, or transfer (router only). `new_experts`: experts per layer a continual stage
        appends (default: the model's n_new_experts); `adapters` the task's own adapters (None: the
        stage's defaults; True: a continual stage gets norm adapters and an obs MLP; False: a
        transfer stage gets none); `own_trunk` True gives a continual stage's task its own copy of
        the trunk's attention, condition encoder, embeddings and action projections
        (sdp/denoiser.py, TaskTrunk); `trunk_rank` r > 0 a continual or transfer stage's task a
        rank-r update of them instead (None: the stage's default; 0: none). `random_crop` (camera
        tasks): True trains on random crops, False (the server's default) on the centre window. Returns {"job_id",
        "status", ...}; with a local file
        the upload's answer is under "dataset"."""
        upload = None
        if _is_dataset_id(dataset):
            dataset_id = str(dataset)
        else:
            upload = self.upload_dataset(dataset)
            dataset_id = upload["id"]
        body = {
            "dataset": dataset_id,
            "mode": mode,
            "env": env,
            "obs_keys": list(obs_keys) if obs_keys is not None else None,
            "steps": steps,
            "evaluate_episodes": evaluate_episodes,
        }
        if eval_every is not None:  # only sent when asked for, so older servers keep working
            body.update(
                eval_every=eval_every,
                eval_episodes=eval_episodes,
                eval_max_steps=eval_max_steps,
                eval_seed=eval_seed,
            )
        if new_experts is not None:
            body["new_experts"] = new_experts
        if adapters is not None:
            body["adapters"] = adapters
        if own_trunk:
            body["own_trunk"] = True
        if trunk_rank is not None:
            body["trunk_rank"] = trunk_rank
        if random_crop is not None:
            body["random_crop"] = random_crop
        job = self._json("POST", f"/tasks/{_seg(task)}/learn", json=body)
        if upload is not None:
            job.setdefault("dataset", upload)
        return job

    # -- jobs ------------------------------------------------------------------------------------

    def job(
        self,
        job_id: str,
        wait: bool = False,
        progress: ProgressFn | None = None,
        poll: float = 0.5,
        timeout: float | None = None,
    ) -> dict[str, Any]:
        """GET /jobs/{id}. With `wait`, poll every `poll` seconds until the job is succeeded, failed
        or cancelled, calling `progress(job)` after each poll, and return the final job (a failed
        job is returned, not raised: look at its "status" and "error"). `timeout` (seconds) bounds
        the wait: TimeoutError after it."""
        info = self._json("GET", f"/jobs/{_seg(job_id)}")
        if progress:
            progress(info)
        deadline = None if timeout is None else time.monotonic() + timeout
        while wait and info.get("status") not in TERMINAL_STATUSES:
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} is still {info.get('status')} after {timeout} s")
            time.sleep(poll)
            info = self._json("GET", f"/jobs/{_seg(job_id)}")
            if progress:
                progress(info)
        return info

    def jobs(self, **filters: Any) -> list[dict[str, Any]]:
        """GET /jobs, newest first; filters (e.g. status="running", task="lift") go as query params."""
        params = {k: v for k, v in filters.items() if v is not None}
        return _items(self._json("GET", "/jobs", params=params), "jobs")

    def cancel(self, job_id: str) -> dict[str, Any]:
        """Ask a queued or running job to stop (cooperative: a running stage stops between steps)."""
        return self._json("POST", f"/jobs/{_seg(job_id)}/cancel")

    # -- policy ----------------------------------------------------------------------------------

    def act(self, task: str, obs_history: Mapping[str, Any], seed: int | None = None) -> np.ndarray:
        """An action chunk (Ta, Da) float32 for the last To observations of each key, oldest first
        ((To, D) arrays, or single frames (D,); camera frames uint8 (To, H, W, 3) or (H, W, 3)). Keys
        the task does not use are ignored, so a robot may send its whole observation dict. The same
        seed and version give the same actions.

        A LeRobot robot observation works as it is (`wire_obs`): numpy arrays or torch tensors
        under `observation.state` and `observation.images.<cam>`, e.g. the frame
        `lerobot.datasets.utils.build_dataset_frame` makes; Da is the task's `action_dim`, its
        dimensions named by GET /tasks/{name}'s `action_names`."""
        return np.asarray(self.act_full(task, obs_history, seed)["actions"], dtype=np.float32)

    def act_full(self, task: str, obs_history: Mapping[str, Any], seed: int | None = None) -> dict[str, Any]:
        """Like `act`, but returns the whole answer: {"task", "version", "seed", "actions"}."""
        body: dict[str, Any] = {"obs": wire_obs(obs_history)}
        body["seed"] = None if seed is None else int(seed)
        return self._json("POST", f"/policy/{_seg(task)}/act", json=body)

    def evaluate(
        self,
        task: str,
        episodes: int = 50,
        max_steps: int | None = None,
        seed: int = 0,
        version: int | None = None,
    ) -> dict[str, Any]:
        """Queue a simulation evaluation of the task's served version (or `version`). Returns the job
        ({"job_id", "status", ...}); its result is {"success_rate", "episodes": [...], ...}."""
        body: dict[str, Any] = {"episodes": int(episodes), "max_steps": max_steps, "seed": int(seed)}
        if version is not None:
            body["version"] = int(version)
        return self._json("POST", f"/tasks/{_seg(task)}/evaluate", json=body)

    # -- tasks and experts -----------------------------------------------------------------------

    def tasks(self) -> list[dict[str, Any]]:
        """GET /tasks: every task with its current version."""
        return _items(self._json("GET", "/tasks"), "tasks")

    def task(self, name: str) -> dict[str, Any]:
        """GET /tasks/{name}: obs keys, To/Ta, versions, parameter counts, evaluations."""
        return self._json("GET", f"/tasks/{_seg(name)}")

    def continual(self) -> dict[str, Any]:
        """GET /continual: the continual matrix, each stage's success curve, and LIBERO's FWT, NBT
        and AUC per task and as means (null where unmeasured)."""
        return self._json("GET", "/continual")

    def set_alias(self, task: str, version: int, pin: bool = False) -> dict[str, Any]:
        """Point the task at one of its versions (a rollback). With `pin`, new versions that register
        leave it there; without, the alias is unpinned and the next version moves it."""
        body = {"version": int(version), "pin": bool(pin)}
        return self._json("PUT", f"/tasks/{_seg(task)}/alias", json=body)

    def usage(self, task: str) -> dict[str, Any]:
        """Per layer, how often the task's router picks each expert."""
        return self._json("GET", f"/tasks/{_seg(task)}/usage")

    def experts(self) -> list[dict[str, Any]]:
        return _items(self._json("GET", "/experts"), "experts")

    def expert(self, expert_id: int) -> dict[str, Any]:
        return self._json("GET", f"/experts/{int(expert_id)}")

    def export(self, task: str, path: str | os.PathLike[str], version: int | None = None) -> Path:
        """Download the task's policy bundle (a zip that `sdp.load_bundle` runs offline) to `path`.
        Written to a temporary file first, so an interrupted download leaves no partial bundle."""
        path = Path(path)
        params = {"version": version} if version is not None else None
        tmp = path.with_name(path.name + ".part")
        try:
            with self._http.stream("GET", f"/tasks/{_seg(task)}/export", params=params) as response:
                if response.status_code >= 400:
                    response.read()
                    raise _api_error(response)
                path.parent.mkdir(parents=True, exist_ok=True)
                with tmp.open("wb") as fh:
                    for chunk in response.iter_bytes():
                        fh.write(chunk)
        except httpx.TransportError as e:
            tmp.unlink(missing_ok=True)
            raise ServiceUnreachable(self.url, str(e) or type(e).__name__) from e
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        tmp.replace(path)
        return path


LEROBOT_IMAGE_PREFIX = "observation.images."  # LeRobot's camera features: observation.images.<cam>


def wire_obs(obs: Mapping[str, Any]) -> dict[str, Any]:
    """An observation dict as /act's JSON takes it.

    - Values may be numpy arrays, torch tensors (any device; converted without importing torch),
      or nested lists. Strings (LeRobot's `task` instruction) are left out.
    - `observation.state` and other low-dim keys go under their own names, as a task imported from
      a LeRobotDataset observes them.
    - A camera `observation.images.<cam>` goes as `<cam>_image`, the task's image key (the
      importer's names), as uint8 (H, W, 3) frames (one, or the last To): a channel-first frame
      (3, H, W) is transposed, and a float frame in [0, 1] (a LeRobot policy's input) is scaled to
      0..255. They are sent raw, `{"shape": [..., H, W, 3], "data": base64 of the bytes}`.
    - Any other uint8 camera frames (..., H, W, 3) are sent raw too (`obs_value`); a `<cam>_image`
      key that holds base64 PNG/JPEG strings or a raw {shape, data} goes as given.
    """
    out: dict[str, Any] = {}
    for key, value in obs.items():
        if key.endswith("_image") and _encoded(value):  # PNG/JPEG base64 or raw {shape, data}: as given
            out[key] = value
            continue
        if isinstance(value, (str, bytes)):
            continue
        arr = _numpy(value)
        if key.startswith(LEROBOT_IMAGE_PREFIX):
            out[key[len(LEROBOT_IMAGE_PREFIX) :] + "_image"] = obs_value(_frames(arr))
        else:
            out[key] = obs_value(arr)
    return out


def _encoded(value: Any) -> bool:
    """Camera frames already in a wire form: a base64 string, a list of them, or {shape, data}."""
    if isinstance(value, (str, dict)):
        return True
    return isinstance(value, list) and bool(value) and all(isinstance(v, str) for v in value)


def _numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor, without importing torch
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _frames(arr: np.ndarray) -> np.ndarray:
    """Camera frames (..., H, W, 3) uint8 from (..., H, W, 3) or (..., 3, H, W), uint8 or [0, 1] floats."""
    if arr.ndim >= 3 and arr.shape[-3] == 3 and arr.shape[-1] != 3:
        arr = np.moveaxis(arr, -3, -1)
    if arr.dtype != np.uint8:
        arr = np.asarray(arr, dtype=np.float64)
        if arr.size and float(np.nanmax(arr)) <= 1.0:
            arr = arr * 255.0
        arr = np.clip(np.rint(np.nan_to_num(arr)), 0, 255).astype(np.uint8)
    return arr


def obs_value(value: Any) -> Any:
    """One observation key as JSON: uint8 camera frames (..., H, W, 3) as raw bytes with their shape,
    frames already encoded (base64 strings, {shape, data}) as given, anything else as nested lists."""
    if _encoded(value):
        return value
    arr = _numpy(value)
    if arr.dtype == np.uint8 and arr.ndim in (3, 4) and arr.shape[-1] == 3:
        data = base64.b64encode(np.ascontiguousarray(arr).tobytes()).decode("ascii")
        return {"shape": list(arr.shape), "data": data}
    return arr.tolist()


def _seg(value: Any) -> str:
    """A URL path segment (task names and job ids are plain words, but quote them anyway)."""
    from urllib.parse import quote

    return quote(str(value), safe="")


def _is_dataset_id(dataset: str | os.PathLike[str]) -> bool:
    """A 64-hex-digit string that is not also a local file is an uploaded dataset's id."""
    text = os.fspath(dataset)
    return bool(_SHA256.match(text)) and not Path(text).exists()


def _items(body: Any, key: str) -> list[dict[str, Any]]:
    """List endpoints answer either a bare list or {key: [...]}: accept both."""
    if isinstance(body, dict) and isinstance(body.get(key), list):
        return body[key]
    return list(body)


def _api_error(response: httpx.Response) -> APIError:
    body: Any = None
    with contextlib.suppress(ValueError):
        body = response.json()
    if isinstance(body, dict) and "detail" in body:
        detail, field = body["detail"], body.get("field")
        if not isinstance(detail, str):  # FastAPI's default list-of-errors form
            first = detail[0] if isinstance(detail, list) and detail else {}
            loc = [str(p) for p in first.get("loc", []) if p not in ("body", "query", "path")]
            field = field or (".".join(loc) or None)
            detail = str(first.get("msg", detail))
        return APIError(response.status_code, detail, field, body)
    text = response.text.strip() or response.reason_phrase or "error"
    return APIError(response.status_code, text.splitlines()[0][:300], None, body)
