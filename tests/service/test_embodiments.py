"""Tasks of another embodiment and without a simulator, through the HTTP API, on SQLite and PostgreSQL.

"a" (7-dim Panda-like actions, base) is registered, then "arm6": a 6-joint arm with no robosuite env,
observing `observation.state` as a LeRobot import names it, as a continual stage. The registry's
golden check passes (a is bit-identical), a's served actions do not change, arm6 serves 6 numbers
per step, its evaluation is refused with a 409 naming why, and GET /continual and the dashboard
show its cells as not evaluable (null, not 0).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from sdp.data.synthetic import OBS_DIMS
from sdp.pipeline import run_stage
from service.db import upgrade
from service.registry import Registry
from tests.sdp.embodiment import JOINT_NAMES, JOINTS, STATE_KEY, joint_dataset_bytes, joint_demos
from tests.service.fixtures import FAST_TRAIN, StageBuilt, register_built, small_config

A_OBS = {k: [0.1 * (i + 1)] * d for i, (k, d) in enumerate(OBS_DIMS.items())}
ARM_OBS = {STATE_KEY: [[0.1, -0.2, 0.3, 0.0, 0.5, -0.4], [0.12, -0.2, 0.31, 0.0, 0.5, -0.38]]}


@pytest.fixture(scope="session")
def arm_stage(tmp_path_factory: pytest.TempPathFactory, stage_outputs: dict[str, StageBuilt]) -> StageBuilt:
    """arm6 as a continual stage on a's library, built as a worker builds it (not registered)."""
    path = tmp_path_factory.mktemp("arm-stage") / "registry.db"
    upgrade(f"sqlite:///{path}")
    reg = Registry.from_url(f"sqlite:///{path}")
    try:
        register_built(reg, "job-a", stage_outputs["a"])
        policy, lib = reg.build_policy_for_stage("arm6", "continual", small_config())
        ids = reg.allocate_expert_ids("job-arm6", policy.cfg.n_new_experts)
        res = run_stage(
            policy,
            lib.mode,
            {"arm6": joint_demos(6, 30)},
            FAST_TRAIN,
            obs_keys={"arm6": [STATE_KEY]},
            new_expert_ids=ids,
        )
    finally:
        reg.dispose()
    return StageBuilt(res.outputs, lib.parent_trunk, lib.mode)


def act(client: TestClient, task: str, obs: dict, seed: int = 5) -> list[list[float]]:
    r = client.post(f"/policy/{task}/act", json={"obs": obs, "seed": seed})
    assert r.status_code == 200, r.text
    return r.json()["actions"]


def test_six_dim_task_joins_a_seven_dim_registry(
    registry: Registry, stage_outputs: dict[str, StageBuilt], arm_stage: StageBuilt, client: TestClient
) -> None:
    register_built(registry, "job-a", stage_outputs["a"])
    before = act(client, "a", A_OBS)
    reg = register_built(registry, "job-arm6", arm_stage)
    assert reg.golden_check["ok"] and {c["task"] for c in reg.golden_check["tasks"]} == {"a", "arm6"}
    assert act(client, "a", A_OBS) == before  # bit for bit

    actions = act(client, "arm6", ARM_OBS)
    assert len(actions) == 8 and {len(a) for a in actions} == {JOINTS}
    assert act(client, "arm6", ARM_OBS) == actions  # same seed, same actions
    single = act(client, "arm6", {STATE_KEY: ARM_OBS[STATE_KEY][0], "observation.images.front": "x"})
    assert len(single[0]) == JOINTS  # a single frame; keys the task does not use are ignored
    r = client.post("/policy/arm6/act", json={"obs": {STATE_KEY: [0.1] * 7}})
    assert r.status_code == 422 and r.json()["field"] == f"obs.{STATE_KEY}"

    arm = client.get("/tasks/arm6").json()
    assert arm["action_dim"] == JOINTS and arm["action_names"] == JOINT_NAMES
    assert arm["env"] is None and arm["evaluable"] is False
    assert arm["obs_keys"] == {STATE_KEY: JOINTS}
    assert arm["params"]["trainable"] < arm["params"]["total"]
    a = client.get("/tasks/a").json()
    assert a["action_dim"] == 7 and a["evaluable"] is True
    summary = {t["name"]: t["action_dim"] for t in client.get("/tasks").json()}
    assert summary == {"a": 7, "arm6": JOINTS}


def test_no_simulator_task_is_not_evaluable(
    registry: Registry, stage_outputs: dict[str, StageBuilt], arm_stage: StageBuilt, client: TestClient
) -> None:
    register_built(registry, "job-a", stage_outputs["a"])
    register_built(registry, "job-arm6", arm_stage)
    registry.add_evaluation(
        "eval-a", "a", 1, {"success_rate": 0.5, "n_episodes": 4, "successes": 2, "ci95": [0.15, 0.85]}
    )

    r = client.post("/tasks/arm6/evaluate", json={"episodes": 2})
    assert r.status_code == 409, r.text
    assert "no simulator" in r.json()["detail"] and r.json()["field"] == "name"
    assert registry.list_jobs(kind="evaluate") == []  # nothing was queued

    view = client.get("/continual").json()
    assert view["tasks"] == ["a", "arm6"]
    last = {c["task"]: c for c in view["rows"][-1]["cells"]}
    assert last["arm6"]["evaluable"] is False and last["arm6"]["success_rate"] is None
    assert last["arm6"]["version"] == 1
    assert last["a"]["evaluable"] is True and last["a"]["success_rate"] == 0.5
    arm_metrics = next(t for t in view["metrics"]["tasks"] if t["task"] == "arm6")
    assert arm_metrics["own"] is None and arm_metrics["fwt"] is None  # unmeasured: null, never 0

    dash = client.get("/dashboard/api/continual").json()
    assert {c["task"]: c["evaluable"] for c in dash["rows"][-1]["cells"]} == {"a": True, "arm6": False}
    tasks = client.get("/dashboard/api/tasks").json()["tasks"]
    assert {t["name"]: (t["evaluable"], t["action_dim"]) for t in tasks} == {
        "a": (True, 7),
        "arm6": (False, JOINTS),
    }
    page = client.get("/dashboard/views/tasks")
    assert page.status_code == 200 and "not evaluable" in page.text


def test_learn_a_dataset_without_simulator(
    registry: Registry, stage_outputs: dict[str, StageBuilt], client: TestClient, tmp_path: Path
) -> None:
    register_built(registry, "job-a", stage_outputs["a"])
    up = client.post("/datasets", files={"file": ("arm6.hdf5", joint_dataset_bytes(), "application/x-hdf5")})
    assert up.status_code in (200, 201), up.text
    ds = up.json()
    assert ds["action_dim"] == JOINTS and ds["env_args"] == {}
    body = {"dataset": ds["id"], "obs_keys": [STATE_KEY], "steps": 10}
    for field in ("eval_every", "evaluate_episodes"):
        r = client.post("/tasks/arm6/learn", json={**body, field: 5})
        assert r.status_code == 422, r.text
        assert r.json()["field"] == field and "no simulator" in r.json()["detail"]
    # another action dim than the trunk's (7) is accepted: the task gets its own projections
    r = client.post("/tasks/arm6/learn", json=body)
    assert r.status_code == 202, r.text
    assert r.json()["params"]["env"] is None and r.json()["params"]["mode"] == "continual"
    # without obs_keys, a dataset lacking robomimic's standard set uses every low-dim key it has
    r = client.post("/tasks/arm7/learn", json={"dataset": ds["id"], "steps": 10})
    assert r.status_code == 202, r.text
    assert r.json()["params"]["obs_keys"] == [STATE_KEY]
