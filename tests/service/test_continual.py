"""GET /continual and the curve and metrics of GET /tasks/{name}, from stored evaluations and curve
points, against a computation by hand: task a (base, then evaluated again after stage 2 with fewer
successes) and task b (continual), each with its stage's curve."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.registry import Registry
from service.settings import Settings
from tests.service.fixtures import StageBuilt, register_built


def result(successes: int, n: int = 10) -> dict:
    from sdp.sim.evaluate import EpisodeResult, EvalResult

    eps = [EpisodeResult(i, 1000 + i, i < successes, 100, 0.5) for i in range(n)]
    return EvalResult("x", eps, 0, 400, 1, 1.0).to_dict()


@pytest.fixture
def chain(registry: Registry, stage_outputs: dict[str, StageBuilt]) -> Registry:
    register_built(registry, "job-a", stage_outputs["a"])
    for step, k in [(0, 0), (10, 6), (20, 4), (30, 5)]:  # peaked at step 10
        registry.add_curve_point("job-a", "a", step, 30, result(k), seed=0)
    registry.add_evaluation("eval-a1", "a", 1, result(5))
    register_built(registry, "job-b", stage_outputs["b"])
    for step, k in [(0, 1), (30, 8)]:
        registry.add_curve_point("job-b", "b", step, 30, result(k), seed=0)
    registry.add_evaluation("eval-a2", "a", 1, result(3))
    registry.add_evaluation("eval-b1", "b", 1, result(8))
    return registry


def test_continual_metrics_by_hand(chain: Registry, settings: Settings) -> None:
    with TestClient(create_app(settings)) as client:
        view = client.get("/continual")
        assert view.status_code == 200, view.text
        v = view.json()
        assert v["tasks"] == ["a", "b"]
        assert [[c["success_rate"] for c in r["cells"]] for r in v["rows"]] == [[0.5, None], [0.3, 0.8]]
        curves = {c["task"]: c for c in v["curves"]}
        assert [p["step"] for p in curves["a"]["points"]] == [0, 10, 20, 30]
        assert [p["success_rate"] for p in curves["b"]["points"]] == [0.1, 0.8]
        assert curves["a"]["stage_index"] == 1 and curves["b"]["stage_index"] == 2
        assert curves["a"]["points"][1]["episodes"] == 10 and len(curves["a"]["points"][1]["ci95"]) == 2
        m = {t["task"]: t for t in v["metrics"]["tasks"]}
        # a: clamped curve 0, .6, .6, .6 -> FWT .45; own .5, after stage 2 .3
        assert m["a"]["fwt"] == pytest.approx(0.45)
        assert m["a"]["nbt"] == pytest.approx(0.5 - 0.3)
        assert m["a"]["nbt_libero"] == pytest.approx(0.6 - 0.3)
        assert m["a"]["auc"] == pytest.approx((0.45 + 0.3) / 2)
        # b: the last task
        assert m["b"]["fwt"] == pytest.approx(0.45) and m["b"]["auc"] == pytest.approx(0.45)
        assert m["b"]["nbt"] is None and m["b"]["nbt_libero"] is None  # missing, not 0
        means = v["metrics"]["means"]
        assert means["fwt"] == pytest.approx(0.45) and means["nbt"] == pytest.approx(0.2)
        assert means["auc"] == pytest.approx((0.375 + 0.45) / 2)
        assert v["metrics"]["counts"] == {"fwt": 2, "nbt": 1, "nbt_libero": 1, "auc": 2}

        a = client.get("/tasks/a").json()
        assert a["metrics"] == m["a"] and a["curve"] == curves["a"]


def test_no_curves_no_metrics_invented(populated: Registry, settings: Settings) -> None:
    """Stages without eval_every and without evaluations: every metric is null, never 0."""
    with TestClient(create_app(settings)) as client:
        v = client.get("/continual").json()
        assert v["curves"] == []
        assert all(t[k] is None for t in v["metrics"]["tasks"] for k in ("fwt", "nbt", "nbt_libero", "auc"))
        detail = client.get("/tasks/b").json()
        assert detail["curve"] is None and detail["metrics"]["fwt"] is None


def test_a_curve_point_is_stored_once(registry: Registry) -> None:
    first = registry.add_curve_point("job-x", "a", 10, 20, result(3), seed=0)
    again = registry.add_curve_point("job-x", "a", 10, 20, result(9), seed=0)  # a redelivered job
    assert again == first and registry.curve("job-x") == [first]
