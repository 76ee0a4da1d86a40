"""Success curves and LIBERO metrics through the HTTP API, with a real worker and robosuite rollouts,
in both modes (embedded; Redis + PostgreSQL): lift -> can -> stack, each learn job with `eval_every`,
each stage followed by evaluations of every task. GET /continual must equal a computation by hand
from what the jobs returned. The policies are tiny and barely trained: this checks the bookkeeping
(which point is which, which evaluation fills which cell), not success rates."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from sdp.continual_metrics import TaskSeries, continual_metrics
from service.app import create_app
from tests.e2e.test_continual_chain import follow
from tests.workers.harness import lift_like_dataset, make_stack

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

SMALL = {"n_layer": 2, "n_emb": 32, "n_head": 2, "expert_hidden": 32, "n_experts": 4, "n_new_experts": 2}
WORKER_ENV = {
    "SDP_MODEL_CONFIG": json.dumps(SMALL),
    "SDP_TRAIN_CONFIG": json.dumps({"batch_size": 8, "warmup_steps": 2, "bf16": False}),
    "SDP_WORKER_TORCH_THREADS": "1",
    "SDP_PROGRESS_INTERVAL_S": "0.2",
    "SDP_EVAL_WORKERS": "1",
}
CHAIN = [("lift", "Lift", 3), ("can", "PickPlaceCan", 1), ("stack", "Stack", 2)]
STEPS, EVERY = 20, 10
EVAL = {"episodes": 1, "max_steps": 8, "seed": 0}


def run(client: TestClient, worker: Any, path: str, body: dict[str, Any]) -> dict[str, Any]:
    r = client.post(path, json=body)
    assert r.status_code == 202, r.text
    states = follow(client, r.json()["job_id"], worker)
    assert states[-1]["status"] == "succeeded", states[-1]
    return {"final": states[-1], "states": states}


@pytest.mark.parametrize("mode", ["embedded", "distributed"])
def test_chain_with_curves(mode: str, tmp_path: Path) -> None:
    with make_stack(mode, tmp_path) as stack:
        worker = stack.start_worker("w", **WORKER_ENV)
        settings = stack.settings.model_copy(update={"queue": stack.queue})
        with TestClient(create_app(settings)) as client:
            curves: dict[str, list[dict[str, Any]]] = {}
            matrix: list[dict[str, float]] = []
            for i, (task, env, kind) in enumerate(CHAIN):
                data = lift_like_dataset(4, 30, env=env, kind=kind)
                up = client.post("/datasets", files={"file": (f"{task}.hdf5", data, "application/x-hdf5")})
                assert up.status_code in (200, 201), up.text
                body = {
                    "dataset": up.json()["id"],
                    "steps": STEPS,
                    "eval_every": EVERY,
                    "eval_episodes": 1,
                    "eval_max_steps": 8,
                }
                job = run(client, worker, f"/tasks/{task}/learn", body)
                curve = job["final"]["result"]["curve"]
                assert [p["step"] for p in curve] == [0, 10, 20]
                assert all(p["episodes"] == 1 and p["total_steps"] == STEPS for p in curve)
                # the job's progress showed the curve being measured while it ran (its training
                # phases are too short here, 10 tiny steps between points, for a poll to catch them
                # for sure: the result's steps say that it trained)
                phases = [s["progress"].get("phase") for s in job["states"]]
                assert "evaluating" in phases
                assert job["final"]["result"]["steps"] == STEPS
                curves[task] = curve
                row = {}
                for t, _, _ in CHAIN[: i + 1]:
                    ev = run(client, worker, f"/tasks/{t}/evaluate", EVAL)["final"]["result"]
                    row[t] = ev["success_rate"]
                matrix.append(row)

            v = client.get("/continual")
            assert v.status_code == 200, v.text
            view = v.json()
            assert view["tasks"] == ["lift", "can", "stack"]
            got = [{c["task"]: c["success_rate"] for c in r["cells"] if c["version"]} for r in view["rows"]]
            assert got == matrix
            served = {c["task"]: [p["success_rate"] for p in c["points"]] for c in view["curves"]}
            assert served == {t: [p["success_rate"] for p in c] for t, c in curves.items()}

            names = [t for t, _, _ in CHAIN]
            by_hand = continual_metrics(
                [
                    TaskSeries(
                        t,
                        curve=[p["success_rate"] for p in curves[t]],
                        own=matrix[k][t],
                        later=[matrix[j][t] for j in range(k + 1, len(CHAIN))],
                    )
                    for k, t in enumerate(names)
                ]
            ).to_dict()
            served_metrics = {t["task"]: t for t in view["metrics"]["tasks"]}
            for t in by_hand["tasks"]:
                assert {k: v for k, v in served_metrics[t["task"]].items() if k != "stage_index"} == t
            assert view["metrics"]["means"] == by_hand["means"]
            # SDP: older tasks are bit-identical and evaluated on the same seeds, so NBT is exactly 0
            assert [served_metrics[t]["nbt"] for t in ("lift", "can")] == [0.0, 0.0]
            assert served_metrics["stack"]["nbt"] is None
            detail = client.get("/tasks/can").json()
            assert detail["metrics"] == served_metrics["can"]
            assert [p["step"] for p in detail["curve"]["points"]] == [0, 10, 20]
