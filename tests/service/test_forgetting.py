"""Zero forgetting through the registry: stages built as a worker builds them (sdp + the registry's
Python API), served over HTTP. An older task's /act answer is the same bytes before and after."""

from __future__ import annotations

from typing import Any

from fastapi.testclient import TestClient

from service.app import create_app
from service.registry import Registry
from service.settings import Settings
from tests.service.fixtures import StageBuilt, build_stage, register_built


def act_bytes(client: TestClient, task: str, obs: dict[str, Any], seed: int) -> bytes:
    r = client.post(f"/policy/{task}/act", json={"obs": obs, "seed": seed})
    assert r.status_code == 200, r.text
    return r.content


def observations(client: TestClient, task: str) -> list[dict[str, Any]]:
    dims = client.get(f"/tasks/{task}").json()["obs_keys"]
    return [
        {k: [[0.3 * j - 0.5 + 0.01 * i for i in range(d)]] * 2 for k, d in dims.items()} for j in range(3)
    ]


def test_a_serves_the_same_bytes_after_b_and_through_rollbacks(
    registry: Registry, settings: Settings, stage_outputs: dict[str, StageBuilt]
) -> None:
    register_built(registry, "job-a", stage_outputs["a"])
    with TestClient(create_app(settings)) as client:
        obs = observations(client, "a")
        before = [act_bytes(client, "a", o, seed) for seed, o in enumerate(obs)]

        # task b, a continual stage trained now on the registry's library, as a worker does it
        job = registry.create_job("learn", "b", {"mode": "continual"})
        assert registry.mark_running(job)
        built = build_stage(registry, job, "b", 1, "continual")
        assert built.mode == "continual" and built.parent_trunk == stage_outputs["a"].outputs.trunk.sha256
        rec = registry.register_stage(job, built.outputs, {}, built.parent_trunk)
        registry.finish_job(job, "succeeded", result={"versions": rec.tasks})
        assert rec.tasks == {"b": 1} and rec.golden_check["ok"]
        assert {c["task"]: c["equal"] for c in rec.golden_check["tasks"]} == {"a": True, "b": True}
        assert [act_bytes(client, "a", o, seed) for seed, o in enumerate(obs)] == before

        # b learned again (version 2), then rolled back and forth: a never moves
        job2 = registry.create_job("learn", "b", {"mode": "continual"})
        built2 = build_stage(registry, job2, "b", 4, "continual")
        assert registry.register_stage(job2, built2.outputs, {}, built2.parent_trunk).tasks == {"b": 2}
        b_obs = observations(client, "b")[0]
        b2 = client.post("/policy/b/act", json={"obs": b_obs, "seed": 0}).json()
        for version in (1, 2, 1):
            assert client.put("/tasks/b/alias", json={"version": version}).status_code == 200
            b_now = client.post("/policy/b/act", json={"obs": b_obs, "seed": 0}).json()
            assert b_now["version"] == version
            assert (b_now["actions"] == b2["actions"]) == (version == 2)
            assert [act_bytes(client, "a", o, seed) for seed, o in enumerate(obs)] == before

        # a router-only transfer stage on top changes nothing either
        job3 = registry.create_job("transfer", "c", {"mode": "transfer"})
        built3 = build_stage(registry, job3, "c", 2, "transfer")
        assert registry.register_stage(job3, built3.outputs, {}, built3.parent_trunk).experts == []
        assert [act_bytes(client, "a", o, seed) for seed, o in enumerate(obs)] == before

    # a fresh server, assembling a from the registry alone, gives the same bytes too
    with TestClient(create_app(settings)) as fresh:
        assert [act_bytes(fresh, "a", o, seed) for seed, o in enumerate(obs)] == before
