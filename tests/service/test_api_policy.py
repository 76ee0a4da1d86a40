"""POST /policy/{task}/act: shapes, determinism, lenient inputs, and 422s that name the field."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import torch
from fastapi.testclient import TestClient

from service.registry import Registry
from service.schemas import ActResponse


def history(client: TestClient, task: str, fill: float = 0.1) -> dict[str, Any]:
    spec = client.get(f"/tasks/{task}").json()
    To = spec["n_obs_steps"]
    return {k: [[fill + 0.01 * i for i in range(d)] for _ in range(To)] for k, d in spec["obs_keys"].items()}


def test_act_returns_a_chunk_and_is_deterministic_per_seed(populated: Registry, client: TestClient) -> None:
    obs = history(client, "a")
    r = client.post("/policy/a/act", json={"obs": obs, "seed": 3})
    assert r.status_code == 200, r.text
    body = r.json()
    assert ActResponse.model_validate(body).model_dump() == body  # the documented shape, nothing else
    assert body["task"] == "a" and body["version"] == 1 and body["seed"] == 3
    assert len(body["actions"]) == 8 and all(len(a) == 7 for a in body["actions"])
    again = client.post("/policy/a/act", json={"obs": obs, "seed": 3}).json()
    other = client.post("/policy/a/act", json={"obs": obs, "seed": 4}).json()
    assert again == body and other["actions"] != body["actions"]
    # exactly what the policy computes in-process with a generator seeded the same way
    policy, _ = populated.task_policy("a")
    x = {k: torch.tensor(v)[None] for k, v in obs.items()}
    want = policy.predict_action(x, "a", generator=torch.Generator().manual_seed(3))[0]
    assert torch.equal(torch.tensor(body["actions"]), want)


def test_a_null_seed_is_random_and_reported(populated: Registry, client: TestClient) -> None:
    obs = history(client, "a")
    r1 = client.post("/policy/a/act", json={"obs": obs}).json()
    r2 = client.post("/policy/a/act", json={"obs": obs, "seed": None}).json()
    assert r1["seed"] != r2["seed"]
    replay = client.post("/policy/a/act", json={"obs": obs, "seed": r1["seed"]}).json()
    assert replay["actions"] == r1["actions"]


def test_single_frames_aliases_and_extra_keys(populated: Registry, client: TestClient) -> None:
    obs = {k: [v[0], v[0]] for k, v in history(client, "a").items()}  # two identical frames
    ref = client.post("/policy/a/act", json={"obs": obs, "seed": 0}).json()["actions"]
    single = {k: v[0] for k, v in obs.items()}  # one frame per key, repeated To times
    assert client.post("/policy/a/act", json={"obs": single, "seed": 0}).json()["actions"] == ref
    one_row = {k: [v[0]] for k, v in obs.items()}
    assert client.post("/policy/a/act", json={"obs": one_row, "seed": 0}).json()["actions"] == ref
    renamed = {("object-state" if k == "object" else k): v for k, v in obs.items()}
    renamed["robot0_joint_pos"] = [[0.0] * 7] * 2
    renamed["agentview_image"] = [[[0, 0, 0]]]  # keys the task does not use are never looked at
    renamed["robot_id"] = "panda-3"
    r = client.post("/policy/a/act", json={"obs": renamed, "seed": 0, "client": "robot-7"})
    assert r.status_code == 200, r.text
    assert r.json()["actions"] == ref


def _bad(obs: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    out = dict(obs)
    out[key] = value
    return out


BAD_OBSERVATIONS = [
    (lambda o: {k: v for k, v in o.items() if k != "robot0_eef_pos"}, "obs.robot0_eef_pos", "missing"),
    (lambda o: _bad(o, "object", [[0.0] * 5] * 2), "obs.object", "6 numbers"),
    (lambda o: _bad(o, "object", [[0.0] * 6] * 3), "obs.object", "last 2 frames"),
    (lambda o: _bad(o, "object", [[0.0] * 6, [0.0] * 5]), "obs.object", "ragged"),
    (lambda o: _bad(o, "object", [["a"] * 6] * 2), "obs.object", "non-numeric"),
    (lambda o: _bad(o, "object", 3.0), "obs.object", "shape"),
    (lambda o: _bad(o, "object", [[[0.0] * 6] * 2]), "obs.object", "shape"),
    (lambda o: _bad(o, "object", [[math.nan] * 6] * 2), "obs.object", "NaN or inf"),
    (lambda o: _bad(o, "object", [[math.inf] * 6] * 2), "obs.object", "NaN or inf"),
    (lambda o: _bad(o, "object", [[1e300] * 6] * 2), "obs.object", "too large"),
]


def test_bad_observations_are_422_naming_the_field(populated: Registry, client: TestClient) -> None:
    for i, (mutate, field, match) in enumerate(BAD_OBSERVATIONS):
        obs = mutate(history(client, "a"))
        r = client.post(
            "/policy/a/act",
            content=json.dumps({"obs": obs, "seed": 0}),  # the stdlib writes NaN and Infinity literals
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 422, (i, r.text)
        assert r.json()["field"] == field, (i, r.text)
        assert match in r.json()["detail"], (i, r.text)


BAD_BODIES = [
    ({}, "obs"),
    ({"obs": []}, "obs"),
    ({"obs": {}}, "obs"),  # the schema says so too (minProperties: 1)
    ({"obs": {"object": [0.0]}, "seed": -1}, "seed"),
    ({"obs": {"object": [0.0]}, "seed": "abc"}, "seed"),
    ({"obs": {"object": [0.0]}, "seed": "5"}, "seed"),  # a string is not a JSON integer
    ({"obs": {"object": [0.0]}, "seed": True}, "seed"),
    ({"obs": {"object": [0.0]}, "seed": 2**53}, "seed"),  # above the schema's maximum (2**53 - 1)
]


def test_bad_bodies_are_422(populated: Registry, client: TestClient) -> None:
    for body, field in BAD_BODIES:
        r = client.post("/policy/a/act", json=body)
        assert r.status_code == 422, (body, r.text)
        assert r.json()["field"] == field, (body, r.text)


def test_not_json_and_unknown_task(populated: Registry, client: TestClient) -> None:
    r = client.post("/policy/a/act", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = client.post("/policy/zzz/act", json={"obs": history(client, "a")})
    assert r.status_code == 404 and r.json()["field"] == "task" and "zzz" in r.json()["detail"]


def test_act_with_episode_seeds_replays_the_evaluators_policy(
    populated: Registry, client: TestClient
) -> None:
    """The evaluator's policy draws call j's noise from episode_seed(episode seed, j); /act with that
    seed returns the same chunk, so a client can replay an evaluation over HTTP (closed_loop.py)."""
    from sdp.bundle import TaskPolicy
    from sdp.seeding import episode_seed

    obs = history(client, "a")
    policy, _ = populated.task_policy("a")
    in_process = TaskPolicy(policy, "a")
    in_process.reset(seed=1234)
    frames = {k: np.asarray(v, np.float32) for k, v in obs.items()}
    for j in range(3):
        r = client.post("/policy/a/act", json={"obs": obs, "seed": episode_seed(1234, j)})
        assert r.status_code == 200, r.text
        assert np.array_equal(np.asarray(r.json()["actions"], np.float32), in_process(frames)), j
