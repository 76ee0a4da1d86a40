"""Datasets, tasks, learn/evaluate queueing, aliases, usage, export, experts and jobs over HTTP."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from fastapi.testclient import TestClient

import sdp
from service.app import create_app
from service.registry import Registry
from service.settings import Settings
from tests.sdp.data.hostile import HOSTILE, make_hostile
from tests.service.fixtures import build_stage, demos_hdf5, register_built


def broker_messages(settings: Settings) -> list[dict[str, Any]]:
    """The Celery messages waiting in the filesystem broker (the test app's default transport)."""
    folder = settings.data_dir / "broker" / "queue"
    out = []
    for path in sorted(folder.glob("*.msg")):
        msg = json.loads(path.read_text())
        out.append({"task": msg["headers"]["task"], "id": msg["headers"]["id"]})
    return out


def upload(client: TestClient, data: bytes, name: str = "demos.hdf5") -> Any:
    return client.post("/datasets", files={"file": (name, data, "application/x-hdf5")})


# -- datasets ------------------------------------------------------------------------------------
def test_upload_validates_and_deduplicates(client: TestClient) -> None:
    data = demos_hdf5(0)
    r = upload(client, data, "lift.hdf5")
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["id"]) == 64 and body["n_demos"] == 6 and body["n_samples"] == 180
    assert body["obs_keys"] == {
        "object": 6,
        "robot0_eef_pos": 3,
        "robot0_eef_quat": 4,
        "robot0_gripper_qpos": 2,
    }
    assert body["action_dim"] == 7 and body["filename"] == "lift.hdf5"
    assert upload(client, data, "again.hdf5").json()["id"] == body["id"]
    assert [d["id"] for d in client.get("/datasets").json()] == [body["id"]]
    assert client.get(f"/datasets/{body['id']}").json()["n_demos"] == 6
    assert client.get("/datasets/" + "0" * 64).status_code == 404


def test_malformed_uploads_are_4xx_naming_the_problem(client: TestClient, tmp_path: Path) -> None:
    r = upload(client, b"this is not hdf5")
    assert r.status_code == 422 and r.json()["field"] == "file" and "HDF5" in r.json()["detail"]
    import h5py

    path = tmp_path / "bad.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data").create_group("demo_0").create_dataset("actions", data=np.zeros((3, 7)))
    r = upload(client, path.read_bytes())
    assert r.status_code == 422 and r.json()["field"] == "data/demo_0/obs" and "obs" in r.json()["detail"]
    r = client.post("/datasets", data={"other": "x"}, files={"notfile": ("x", b"y")})
    assert r.status_code == 422 and "'file'" in r.json()["detail"]
    r = client.post("/datasets", content=b"raw bytes", headers={"content-type": "application/octet-stream"})
    assert r.status_code == 422 and r.json()["field"] == "file"
    r = client.post(
        "/datasets", content=b"--x\r\nbroken", headers={"content-type": "multipart/form-data; boundary=x"}
    )
    assert r.status_code == 422


def test_hostile_uploads_are_422_naming_the_field_and_store_nothing(
    client: TestClient, registry: Registry, tmp_path: Path
) -> None:
    """Links, external raw storage (the issue's case: a server file read into a user's dataset),
    virtual datasets, non-numeric arrays, bad counts and a 32 GB declaration in a few KB (against the
    default 1 GiB upload limit's budget): each a 422 naming the field, and the registry is unchanged."""
    for case in HOSTILE:
        path = tmp_path / f"{case.name}.hdf5"
        path.write_bytes(demos_hdf5(0))
        make_hostile(case, path, tmp_path / "server")
        r = upload(client, path.read_bytes())
        assert r.status_code == 422, (case.name, r.text)
        assert r.json()["field"] == case.field, (case.name, r.text)
        assert case.message in r.json()["detail"], (case.name, r.text)
    assert client.get("/datasets").json() == [] and registry.list_datasets() == []
    r = upload(client, demos_hdf5(0))  # and the service still takes a good file
    assert r.status_code == 200 and [d["id"] for d in client.get("/datasets").json()] == [r.json()["id"]]


def test_the_read_budget_follows_the_upload_limit(settings: Settings) -> None:
    """A file under the upload limit whose arrays declare more than 4x the limit is refused."""
    small = settings.model_copy(update={"max_upload_mb": 0.25})  # the file is ~50 KiB: under it
    data = demos_hdf5(0)
    assert len(data) < small.max_upload_bytes and small.max_read_bytes == 2**20
    buf = io.BytesIO(data)
    with h5py.File(buf, "a") as f:  # 2 MB of obs, declared in unwritten chunks
        del f["data/demo_0/obs/object"]
        f["data/demo_0/obs"].create_dataset("object", shape=(30, 16_384), dtype="f4", chunks=(1, 1024))
    with TestClient(create_app(small)) as c:
        r = upload(c, buf.getvalue())
        assert r.status_code == 422 and r.json()["field"] == "data/demo_0/obs/object", r.text
        assert "budget of 1,048,576 bytes" in r.json()["detail"]
        assert c.get("/datasets").json() == []
        assert upload(c, data).status_code == 200


def test_oversized_uploads_are_413(settings: Settings) -> None:
    tiny = settings.model_copy(update={"max_upload_mb": 0.01})  # 10 KiB; the file is ~50 KiB
    data = demos_hdf5(0)
    with TestClient(create_app(tiny)) as c:
        r = upload(c, data)
        assert r.status_code == 413 and r.json()["field"] == "file"
        # without a Content-Length (chunked), the stream is cut off as it passes the limit
        boundary = "sdpboundary"
        head = (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="a.hdf5"\r\n\r\n'.encode()
        )

        def body():  # noqa: ANN202
            yield head
            for i in range(0, len(data), 4096):
                yield data[i : i + 4096]
            yield f"\r\n--{boundary}--\r\n".encode()

        r = c.post(
            "/datasets", content=body(), headers={"content-type": f"multipart/form-data; boundary={boundary}"}
        )
        assert r.status_code == 413
        assert not list((tiny.data_dir / "uploads").glob("*")), "temp files are removed"


# -- learn ---------------------------------------------------------------------------------------
def test_learn_queues_a_base_then_continual_stage(
    client: TestClient, settings: Settings, registry: Registry
) -> None:
    sha = upload(client, demos_hdf5(0)).json()["id"]
    r = client.post("/tasks/lift/learn", json={"dataset": sha, "steps": 50})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] == "queued" and job["kind"] == "learn" and job["params"]["mode"] == "base"
    assert job["params"]["obs_keys"] == ["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
    assert job["params"]["env"] == "Synthetic0"
    assert broker_messages(settings) == [{"task": "sdp.learn", "id": job["job_id"]}]
    got = client.get(f"/jobs/{job['job_id']}").json()
    assert got["status"] == "queued" and got["broker_task_id"] == job["job_id"]
    assert got["progress"] == {"step": None, "total_steps": None, "loss": None}
    # one stage per task at a time, and one base stage at a time
    r = client.post("/tasks/lift/learn", json={"dataset": sha})
    assert r.status_code == 409 and job["job_id"] in r.json()["detail"]
    r = client.post("/tasks/can/learn", json={"dataset": sha})
    assert r.status_code == 409 and "base stage" in r.json()["detail"]
    # nothing is registered yet: continual and transfer have no experts to build on
    for mode in ("continual", "transfer"):
        r = client.post("/tasks/can/learn", json={"dataset": sha, "mode": mode})
        assert r.status_code == 409 and "experts" in r.json()["detail"]


def test_learn_on_a_populated_registry(populated: Registry, client: TestClient, settings: Settings) -> None:
    sha = upload(client, demos_hdf5(2)).json()["id"]
    r = client.post(
        "/tasks/c/learn",
        json={"dataset": sha, "mode": "transfer", "obs_keys": ["object-state", "robot0_eef_pos"]},
    )
    assert r.status_code == 202, r.text
    assert r.json()["kind"] == "transfer" and r.json()["params"]["obs_keys"] == ["object", "robot0_eef_pos"]
    r = client.post("/tasks/d/learn", json={"dataset": sha, "mode": "transfer", "new_experts": 8})
    assert r.status_code == 422 and r.json()["field"] == "new_experts" and "continual" in r.json()["detail"]
    r = client.post("/tasks/d/learn", json={"dataset": sha, "mode": "transfer", "own_trunk": True})
    assert r.status_code == 422 and r.json()["field"] == "own_trunk" and "continual" in r.json()["detail"]
    r = client.post(
        "/tasks/a/learn", json={"dataset": sha, "new_experts": 8, "adapters": True, "own_trunk": True}
    )  # continual
    assert r.status_code == 202 and r.json()["params"]["mode"] == "continual"
    assert r.json()["params"]["new_experts"] == 8 and r.json()["params"]["adapters"] is True
    assert r.json()["params"]["own_trunk"] is True and r.json()["params"]["trunk_rank"] is None
    r = client.post(
        "/tasks/d/learn", json={"dataset": sha, "mode": "transfer", "trunk_rank": 2, "own_trunk": True}
    )
    assert r.status_code == 422 and r.json()["field"] in ("own_trunk", "trunk_rank")
    r = client.post(
        "/tasks/d/learn", json={"dataset": sha, "mode": "continual", "trunk_rank": 2, "own_trunk": True}
    )
    assert (
        r.status_code == 422
        and r.json()["field"] == "trunk_rank"
        and "one or the other" in r.json()["detail"]
    )
    r = client.post("/tasks/e/learn", json={"dataset": sha, "mode": "transfer", "trunk_rank": 2})
    assert r.status_code == 202 and r.json()["params"]["trunk_rank"] == 2
    assert [m["task"] for m in broker_messages(settings)] == ["sdp.learn", "sdp.learn", "sdp.learn"]


LEARN_ERRORS = [
    ({"dataset": "f" * 64}, 404, "dataset"),
    ({"dataset": "SHA", "obs_keys": ["object", "nope"]}, 422, "obs_keys.1"),
    ({"dataset": "SHA", "obs_keys": ["object", "object-state"]}, 422, "obs_keys.1"),
    ({"dataset": "SHA", "obs_keys": []}, 422, "obs_keys"),
    ({"dataset": "SHA", "steps": 0}, 422, "steps"),
    ({"dataset": "SHA", "steps": 10**9}, 422, "steps"),
    ({"dataset": "SHA", "mode": "sideways"}, 422, "mode"),
    ({"dataset": "SHA", "evaluate_episodes": -1}, 422, "evaluate_episodes"),
    ({"dataset": "SHA", "new_experts": 0}, 422, "new_experts"),
    ({"dataset": "SHA", "new_experts": 8}, 422, "new_experts"),  # the registry is empty: a base stage
    ({"dataset": "SHA", "adapters": True}, 422, "adapters"),
    ({"dataset": "SHA", "adapters": "maybe"}, 422, "adapters"),
    ({"dataset": "SHA", "own_trunk": True}, 422, "own_trunk"),  # a base stage
    ({"dataset": "SHA", "own_trunk": "maybe"}, 422, "own_trunk"),
    ({"dataset": "SHA", "trunk_rank": 2}, 422, "trunk_rank"),  # a base stage
    ({"dataset": "SHA", "trunk_rank": -1}, 422, "trunk_rank"),
    ({"dataset": "SHA", "trunk_rank": 65}, 422, "trunk_rank"),
    ({"dataset": "SHA", "random_crop": True}, 422, "random_crop"),  # a state-only task
    ({"dataset": "SHA", "random_crop": "maybe"}, 422, "random_crop"),
    ({"dataset": "SHA", "stpes": 10}, 422, "stpes"),
    ({}, 422, "dataset"),
]


def test_learn_validation(client: TestClient) -> None:
    sha = upload(client, demos_hdf5(0)).json()["id"]
    for body, status, field in LEARN_ERRORS:
        body = {k: (sha if v == "SHA" else v) for k, v in body.items()}
        r = client.post("/tasks/lift/learn", json=body)
        assert r.status_code == status, (body, r.text)
        assert r.json()["field"] == field, (body, r.text)
    assert client.get("/jobs").json() == []


def test_learn_bad_task_name(client: TestClient) -> None:
    sha = upload(client, demos_hdf5(0)).json()["id"]
    r = client.post("/tasks/bad name!/learn", json={"dataset": sha})
    assert r.status_code == 422 and r.json()["field"] == "name"


# -- tasks -----------------------------------------------------------------------------------------
def test_task_list_and_detail(populated: Registry, client: TestClient) -> None:
    tasks = client.get("/tasks").json()
    assert [t["name"] for t in tasks] == ["a", "b"] and all(t["version"] == 1 for t in tasks)
    d = client.get("/tasks/b").json()
    assert d["obs_keys"]["object"] == 6 and d["n_obs_steps"] == 2 and d["n_action_steps"] == 8
    assert d["version"] == 1 and [v["version"] for v in d["versions"]] == [1]
    assert d["versions"][0]["stage"] == "continual" and d["versions"][0]["candidates"] == [6, 6]
    assert set(d["params"]) == {"total", "active", "trainable"} and d["evaluations"] == []
    assert client.get("/tasks/nope").status_code == 404


def test_alias_rollback_and_pin(populated: Registry, client: TestClient) -> None:
    r = client.put("/tasks/a/alias", json={"version": 1})
    assert r.status_code == 200 and r.json() == {"task": "a", "version": 1, "previous": 1, "pinned": False}
    r = client.put("/tasks/a/alias", json={"version": 2})
    assert r.status_code == 404 and r.json()["field"] == "version"
    assert client.put("/tasks/zz/alias", json={"version": 1}).status_code == 404
    assert client.put("/tasks/a/alias", json={"version": 0}).status_code == 422
    assert client.put("/tasks/a/alias", json={}).status_code == 422
    r = client.put("/tasks/a/alias", json={"version": 1, "pin": "maybe"})
    assert r.status_code == 422 and r.json()["field"] == "pin"
    assert client.get("/tasks/a").json()["pinned"] is False


def test_a_pinned_alias_keeps_serving_its_version(populated: Registry, client: TestClient) -> None:
    obs = {k: [0.1] * d for k, d in client.get("/tasks/b").json()["obs_keys"].items()}
    r = client.put("/tasks/b/alias", json={"version": 1, "pin": True})
    assert r.status_code == 200 and r.json() == {"task": "b", "version": 1, "previous": 1, "pinned": True}
    built = build_stage(populated, "job-b2", "b", 1, "continual")
    assert register_built(populated, "job-b2", built).tasks == {"b": 2}
    task = client.get("/tasks/b").json()
    assert task["version"] == 1 and task["pinned"] is True
    assert [(v["version"], v["current"]) for v in task["versions"]] == [(1, True), (2, False)]
    assert [(t["name"], t["version"], t["pinned"]) for t in client.get("/tasks").json()] == [
        ("a", 1, False),
        ("b", 1, True),
    ]
    assert client.post("/policy/b/act", json={"obs": obs, "seed": 0}).json()["version"] == 1
    # move it and keep it pinned, then unpin it in place (a PUT without pin unpins)
    r = client.put("/tasks/b/alias", json={"version": 2, "pin": True})
    assert r.json() == {"task": "b", "version": 2, "previous": 1, "pinned": True}
    assert client.post("/policy/b/act", json={"obs": obs, "seed": 0}).json()["version"] == 2
    r = client.put("/tasks/b/alias", json={"version": 2})
    assert r.json()["pinned"] is False and client.get("/tasks/b").json()["pinned"] is False


def test_usage(populated: Registry, client: TestClient) -> None:
    u = client.get("/tasks/b/usage").json()
    assert u["version"] == 1 and [layer["layer"] for layer in u["layers"]] == [0, 1]
    ids = [e["id"] for e in u["layers"][0]["experts"]]
    assert ids == [0, 1, 2, 3, 4, 5]
    assert abs(sum(e["frequency"] for e in u["layers"][0]["experts"]) - 1) < 1e-5
    assert client.get("/tasks/b/usage?version=1").json() == u
    assert client.get("/tasks/b/usage?version=5").status_code == 404
    assert client.get("/tasks/zz/usage").status_code == 404


def test_export_runs_offline_like_act(populated: Registry, client: TestClient, tmp_path: Path) -> None:
    r = client.get("/tasks/b/export")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert "b-v1.sdp.zip" in r.headers["content-disposition"]
    path = tmp_path / "b.sdp.zip"
    path.write_bytes(r.content)
    offline = sdp.load_bundle(path, seed=5)
    obs = {k: np.full((2, d), 0.2, np.float32) for k, d in offline.policy.tasks["b"].obs_dims.items()}
    from sdp.seeding import episode_seed

    # the bundle's first call of an episode seeded 5 draws the noise that /act draws for that seed
    served = client.post(
        "/policy/b/act", json={"obs": {k: v.tolist() for k, v in obs.items()}, "seed": episode_seed(5, 0)}
    ).json()
    assert offline(obs).tolist() == served["actions"]
    assert sorted(offline.policy.moe_layers[0].expert_ids()) == [0, 1, 2, 3, 4, 5]
    assert client.get("/tasks/zz/export").status_code == 404
    import zipfile

    assert "manifest.json" in zipfile.ZipFile(io.BytesIO(r.content)).namelist()


def test_evaluate_queues_a_job(populated: Registry, client: TestClient, settings: Settings) -> None:
    r = client.post("/tasks/a/evaluate", json={"episodes": 3, "max_steps": 50, "seed": 1})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["kind"] == "evaluate" and job["params"] == {
        "version": 1,
        "episodes": 3,
        "max_steps": 50,
        "seed": 1,
        "env": "Synthetic0",
    }
    assert broker_messages(settings) == [{"task": "sdp.evaluate", "id": job["job_id"]}]
    assert client.post("/tasks/a/evaluate").status_code == 202  # every field has a default
    assert client.post("/tasks/zz/evaluate", json={}).status_code == 404
    assert client.post("/tasks/a/evaluate", json={"episodes": 0}).json()["field"] == "episodes"
    assert client.post("/tasks/a/evaluate", json={"version": 4}).json()["field"] == "version"


# -- experts ---------------------------------------------------------------------------------------
def test_experts_and_lineage(populated: Registry, client: TestClient) -> None:
    experts = client.get("/experts").json()
    assert [(e["id"], e["layer"]) for e in experts][:3] == [(0, 0), (0, 1), (1, 0)]
    assert len(experts) == 12 and len(client.get("/experts?layer=1").json()) == 6
    e4 = client.get("/experts/4").json()
    assert e4["lineage"]["job_id"] == "job-b" and e4["lineage"]["stage"] == "continual"
    assert e4["lineage"]["parent_trunk"] == e4["lineage"]["trunk"] and e4["lineage"]["bank"] == [4, 5]
    assert [(r["task"], r["version"]) for r in e4["candidate_of"]] == [("b", 1)]
    e0 = client.get("/experts/0").json()
    assert {r["task"] for r in e0["candidate_of"]} == {"a", "b"}
    assert e0["lineage"]["parent_trunk"] is None and e0["lineage"]["stage"] == "base"
    assert {r["task"] for r in e0["selected_by"]} <= {"a", "b"}
    assert client.get("/experts/99").status_code == 404
    assert client.get("/experts/-1").status_code == 422


# -- jobs ------------------------------------------------------------------------------------------
def test_jobs_list_get_cancel(populated: Registry, client: TestClient) -> None:
    queued = client.post("/tasks/a/evaluate", json={"episodes": 2}).json()["job_id"]
    running = populated.create_job("evaluate", "b", {})
    populated.mark_running(running)
    populated.update_progress(running, {"step": 3, "total_steps": 10, "loss": 0.5, "eta_s": 2.0})
    jobs = client.get("/jobs").json()
    assert {j["id"] for j in jobs} == {queued, running}
    assert [j["id"] for j in client.get("/jobs?status=running").json()] == [running]
    assert [j["id"] for j in client.get("/jobs?task=a&kind=evaluate").json()] == [queued]
    j = client.get(f"/jobs/{running}").json()
    assert j["progress"] == {"step": 3, "total_steps": 10, "loss": 0.5, "eta_s": 2.0}
    assert j["history"] == [{"step": 3, "loss": 0.5}]
    assert client.post(f"/jobs/{queued}/cancel").json()["status"] == "cancelled"
    r = client.post(f"/jobs/{running}/cancel").json()
    assert r["status"] == "running" and r["cancel_requested"] is True
    assert client.post(f"/jobs/{queued}/cancel").status_code == 409
    assert client.get("/jobs/nope").status_code == 404
    assert client.post("/jobs/nope/cancel").status_code == 404
    assert client.get("/jobs?status=weird").status_code == 422


NUL_REQUESTS = [
    ("get", "/tasks/a%00b", {}),
    ("get", "/tasks/a%00/usage", {}),
    ("get", "/tasks/a%00/export", {}),
    ("get", "/datasets/a%00", {}),
    ("get", "/jobs/a%00", {}),
    ("get", "/jobs?task=a%00", {}),
    ("post", "/jobs/a%00/cancel", {}),
    ("put", "/tasks/a%00/alias", {"json": {"version": 1}}),
    ("post", "/tasks/a%00/evaluate", {"json": {}}),
    ("post", "/policy/a%00/act", {"json": {"obs": {}}}),
    ("post", "/tasks/a/learn", {"json": {"dataset": "a\x00"}}),
    ("post", "/tasks/a%00/learn", {"json": {"dataset": "a"}}),
]


def test_nul_characters_are_never_a_server_error(populated: Registry, client: TestClient) -> None:
    """PostgreSQL text cannot hold NUL: such a key is simply unknown, on both backends."""
    for method, path, kw in NUL_REQUESTS:
        r = getattr(client, method)(path, **kw)
        assert 400 <= r.status_code < 500 or r.json() == [], (path, r.text)  # a list filter matches nothing


def test_nul_in_a_learn_body_is_not_a_server_error(populated: Registry, client: TestClient) -> None:
    sha = upload(client, demos_hdf5(3)).json()["id"]
    r = client.post("/tasks/c/learn", json={"dataset": sha, "env": "Lift\x00", "mode": "transfer"})
    assert r.status_code in (202, 422), r.text
    r = client.post("/tasks/d/learn", json={"dataset": sha, "obs_keys": ["object\x00"], "mode": "transfer"})
    assert r.status_code == 422, r.text
