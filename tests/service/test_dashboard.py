"""Dashboard data and HTML without a browser, and the library the browser test shares: a base stage
(task a) and a continual stage (task b), built with sdp directly; evaluations of both (a: before and
after stage 2, b: with a routing trace from TaskPolicy.trace); each stage's success curve (3 points);
a failed job and a running one. The charts are drawn in the browser from the JSON views (the browser
test); here: the JSON they are drawn from, the containers the page holds for them, and the assets."""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from fastapi.testclient import TestClient

from sdp.bundle import TaskPolicy
from sdp.data.synthetic import synthetic_demos
from sdp.sim.evaluate import EpisodeResult, EvalResult
from service.api.dashboard import STATIC, STATIC_FILES
from service.app import create_app
from service.registry import Registry
from service.settings import Settings
from tests.service.fixtures import StageBuilt, register_built


@dataclass(frozen=True)
class Library:
    running_job: str
    failed_job: str
    trace_eval: int
    n_layers: int
    trace_points: int


def routing_trace(
    registry: Registry, task: str, kind: int, phases: int = 4, phase_len: int = 40
) -> list[dict]:
    """The trace an evaluation stores for its traced episode: one entry per policy call,
    {"step", "scores", "candidates"}, from TaskPolicy.trace on an observation stream made of
    `phases` synthetic episodes back to back (so the observations change over the episode)."""
    policy, _ = registry.task_policy(task)
    tp = TaskPolicy(policy, task)
    eps = synthetic_demos(kind, phases, phase_len, seed=7).episodes
    frames = {k: np.concatenate([e.obs[k] for e in eps]) for k in eps[0].obs}
    To, Ta = policy.cfg.n_obs_steps, policy.cfg.n_action_steps
    trace = []
    for step in range(0, phases * phase_len, Ta):
        lo = max(0, step - To + 1)
        hist = {}
        for k, a in frames.items():
            h = a[lo : step + 1]
            hist[k] = np.concatenate([np.repeat(h[:1], To - len(h), 0), h])  # (To, D)
        trace.append({"step": step, **tp.trace(hist)})
    return trace


def eval_result(task: str, successes: int, n: int, trace: list[dict] | None = None, seed: int = 0) -> dict:
    """EvalResult.to_dict() of n episodes, the first `successes` of them successful."""
    steps0 = trace[-1]["step"] + 8 if trace else 120
    eps = [EpisodeResult(i, 1000 + i, i < successes, steps0 if i == 0 else 90 + 7 * i, 0.5) for i in range(n)]
    return EvalResult(task, eps, seed, 400, 1, 0.5 * n, trace=trace).to_dict()


# each stage's success curve while it trained: (step, successes of 20)
CURVES = {"job-a": ("a", [(0, 0), (6, 10), (12, 18)]), "job-b": ("b", [(0, 2), (6, 12), (12, 14)])}


def build_library(registry: Registry, stages: dict[str, StageBuilt]) -> Library:
    for job, (task, points) in CURVES.items():
        for step, successes in points:
            registry.add_curve_point(job, task, step, 12, eval_result(task, successes, 20), seed=0)
    register_built(registry, "job-a", stages["a"])
    registry.add_evaluation("eval-a1", "a", 1, eval_result("a", 18, 20))
    register_built(registry, "job-b", stages["b"])
    registry.add_evaluation("eval-a2", "a", 1, eval_result("a", 15, 20, seed=1))  # noise: the same version
    trace = routing_trace(registry, "b", kind=1)
    ev = registry.add_evaluation("eval-b1", "b", 1, eval_result("b", 14, 20, trace))
    failed = registry.create_job("evaluate", "a", {"episodes": 20})
    registry.mark_running(failed)
    registry.finish_job(
        failed, "failed", error="RuntimeError: MuJoCo simulation became unstable\n  at env step 37"
    )
    running = registry.create_job("learn", "c", {"mode": "continual", "steps": 200})
    registry.mark_running(running)
    for step in range(0, 60, 10):
        registry.update_progress(
            running, {"step": step, "total_steps": 200, "loss": 1.2 / (1 + step / 8), "eta_s": 200 - step}
        )
    return Library(running, failed, int(ev["id"]), len(trace[0]["scores"]), len(trace))


# -- tests -----------------------------------------------------------------------------------------
API = ("overview", "tasks", "usage", "skills", "continual", "pool", "jobs")
VIEWS = ("overview", "tasks", "usage", "skills", "continual", "pool", "jobs")
CHART_JS = STATIC / "charts.js"
CHARTS = ("success", "heatmap", "histogram", "skills", "matrix", "curves", "growth", "membership", "loss")


def charts(html: str) -> list[str]:
    """The chart containers of a page or fragment, as `name` or `name:option`."""
    out = []
    for attrs in re.findall(r'<div class="vega" data-chart="([^"]+)"([^>]*)>', html):
        name, rest = attrs
        opt = re.search(r'data-(?:task|job)="([^"]+)"', rest)
        out.append(f"{name}:{opt.group(1)}" if opt else name)
    return out


@pytest.fixture
def library(registry: Registry, stage_outputs: dict[str, StageBuilt]) -> Library:
    return build_library(registry, stage_outputs)


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    """The app on the test database, its lifespan running."""
    with TestClient(create_app(settings)) as c:
        yield c


def test_empty_registry_says_how_to_start(client: TestClient) -> None:
    for name in API:
        assert client.get(f"/dashboard/api/{name}").status_code == 200, name
    ov = client.get("/dashboard/api/overview").json()
    assert ov["n_tasks"] == 0 and ov["n_stages"] == 0
    page = client.get("/dashboard")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert "sdp demos generate --task lift --episodes 100 --out lift.hdf5" in page.text
    assert "sdp learn lift --dataset lift.hdf5" in page.text
    assert "Could not load" not in page.text
    for view in VIEWS:
        assert client.get(f"/dashboard/views/{view}").status_code == 200, view


def test_every_view_works_with_one_task(
    registry: Registry, stage_outputs: dict[str, StageBuilt], client: TestClient
) -> None:
    register_built(registry, "job-a", stage_outputs["a"])
    page = client.get("/dashboard").text
    assert "Could not load" not in page
    assert charts(page) == ["success", "heatmap", "histogram:a", "matrix", "growth", "membership"]
    assert "No success curves yet" in page  # no curve points: no empty chart
    usage = client.get("/dashboard/api/usage", params={"layer": 1}).json()
    assert [r["task"] for r in usage["rows"]] == ["a"]
    assert abs(sum(c["frequency"] for c in usage["rows"][0]["cells"]) - 1) < 1e-5
    matrix = client.get("/dashboard/api/continual").json()
    assert matrix["tasks"] == ["a"] and len(matrix["rows"]) == 1
    assert matrix["rows"][0]["cells"][0]["success_rate"] is None  # not evaluated
    # no curve and no evaluation: every metric of a is missing ("–"), none is 0
    row = re.search(r'<tr data-task="a">(.*?)</tr>', client.get("/dashboard/views/continual").text).group(1)
    assert re.findall(r"<td[^>]*>(.*?)</td>", row) == ["1", "–", "–", "–", "–", "0 / 0"]


def test_views_hold_the_registry(library: Library, client: TestClient) -> None:
    tasks = {t["name"]: t for t in client.get("/dashboard/api/tasks").json()["tasks"]}
    assert tasks["a"]["made_by"]["kind"] == "base" and tasks["b"]["made_by"]["kind"] == "continual"
    assert tasks["a"]["evaluations"][0]["success_rate"] == 0.75  # newest first
    assert tasks["b"]["evaluations"][0]["episodes"] == 20 and tasks["b"]["evaluations"][0]["has_trace"]
    assert tasks["b"]["params"]["trainable"] < tasks["b"]["params"]["total"]

    usage = client.get("/dashboard/api/usage").json()
    ids = [e["id"] for e in usage["experts"]]
    assert ids == [0, 1, 2, 3, 4, 5]
    rows = {r["task"]: {c["expert"] for c in r["cells"]} for r in usage["rows"]}
    assert rows == {"a": {0, 1, 2, 3}, "b": {0, 1, 2, 3, 4, 5}}  # a cannot select b's experts
    assert charts(client.get("/dashboard/views/usage").text) == ["heatmap", "histogram:a", "histogram:b"]

    skills = client.get("/dashboard/api/skills", params={"layer": 1}).json()
    assert skills["evaluation"]["id"] == library.trace_eval and skills["evaluation"]["task"] == "b"
    assert len(skills["steps"]) == library.trace_points and skills["steps"][1] == 8
    assert [s["expert"] for s in skills["series"]] == [0, 1, 2, 3, 4, 5]
    for i in range(len(skills["steps"])):
        assert abs(sum(s["scores"][i] for s in skills["series"]) - 1) < 1e-4  # softmax over candidates
    assert skills["episode_success"] is True and skills["expert_stage"]["4"] == 2

    matrix = client.get("/dashboard/api/continual").json()
    assert matrix["tasks"] == ["a", "b"]
    (a1, b1), (a2, b2) = (r["cells"] for r in matrix["rows"])
    assert a1["success_rate"] == 0.9 and not a1["fell"] and b1["version"] is None
    assert a2["success_rate"] == 0.75 and a2["fell"] and abs(a2["delta"] + 0.15) < 1e-9
    assert b2["success_rate"] == 0.7 and not b2["fell"]
    assert charts(client.get("/dashboard/views/continual").text) == ["matrix", "curves"]

    pool = client.get("/dashboard/api/pool").json()
    assert [s["pool"] for s in pool["stages"]] == [[4, 0], [4, 2]]
    assert pool["rare_threshold"] == 0.5
    by_id = {e["id"]: e for e in pool["experts"]}
    assert by_id[4]["candidate_of"] == ["b"] and by_id[0]["candidate_of"] == ["a", "b"]
    freq = pool["frequency"]
    n_cand = {"a": 4, "b": 6}
    for e in pool["experts"]:
        eid = str(e["id"])
        share = sum(freq[t].get(eid, 0) for t in pool["tasks"]) / 2
        usage = sum(freq[t][eid] * n_cand[t] for t in e["candidate_of"]) / len(e["candidate_of"])
        assert e["share"] == pytest.approx(share) and e["usage"] == pytest.approx(usage)
        assert e["rare"] == (usage < 0.5)

    jobs = client.get("/dashboard/api/jobs").json()
    assert jobs["active"] == 1
    running, failed = jobs["jobs"]
    assert running["id"] == library.running_job and running["fraction"] == 50 / 200
    assert [p["step"] for p in running["history"]] == [0, 10, 20, 30, 40, 50]
    assert failed["status"] == "failed" and "unstable" in failed["error"]
    # a loss chart for the running job; none for the failed evaluation without a loss curve
    assert charts(client.get("/dashboard/views/jobs").text) == [f"loss:{library.running_job}"]


def test_continual_view_has_curves_and_metrics(library: Library, client: TestClient) -> None:
    view = client.get("/dashboard/api/continual").json()
    curves = {c["task"]: c for c in view["curves"]}
    assert [(c["stage_index"], c["job_id"], c["version"]) for c in view["curves"]] == [
        (1, "job-a", 1),
        (2, "job-b", 1),
    ]
    a = curves["a"]["points"]
    assert [(p["step"], p["success_rate"], p["episodes"]) for p in a] == [
        (0, 0.0, 20),
        (6, 0.5, 20),
        (12, 0.9, 20),
    ]
    assert all(lo <= p["success_rate"] <= hi for p in a for lo, hi in [p["ci95"]])

    metrics = {t["task"]: t for t in view["metrics"]["tasks"]}
    assert metrics["a"]["fwt"] == pytest.approx((0 + 0.5 + 0.9) / 3)
    assert metrics["a"]["nbt"] == pytest.approx(0.9 - 0.75)  # its success after stage 1, minus after 2
    assert metrics["b"]["nbt"] is None and metrics["b"]["nbt_libero"] is None  # the last task

    table = client.get("/dashboard/views/continual").text
    table = table[table.index('<table class="tasks metrics">') :]
    row_b = re.search(r'<tr data-task="b">(.*?)</tr>', table).group(1)
    cells = re.findall(r"<td[^>]*>(.*?)</td>", row_b)
    assert cells == ["2", f"{metrics['b']['fwt']:.2f}", "–", "–", f"{metrics['b']['auc']:.2f}", "0 / 0"]
    assert "0.00" not in row_b  # missing is never shown as 0
    mean = re.search(r'<tr class="mean">(.*?)</tr>', table).group(1)
    assert f"{view['metrics']['means']['nbt']:.2f} <small>(1)</small>" in mean  # the mean of a's NBT only


def test_errors_are_readable(library: Library, client: TestClient) -> None:
    r = client.get("/dashboard/api/usage", params={"layer": library.n_layers})
    assert (
        r.status_code == 422
        and r.json()["field"] == "layer"
        and "layer must be in [0, 1]" in r.json()["detail"]
    )
    r = client.get("/dashboard/views/skills", params={"evaluation": 999})
    assert r.status_code == 404 and r.json()["field"] == "evaluation"
    assert client.get("/dashboard/views/nope").status_code == 422
    assert client.get("/dashboard/api/pool", params={"layer": -1}).status_code == 422
    assert client.get("/dashboard/static/../app.py").status_code == 404


def test_assets_are_served_and_vendored_at_the_pinned_versions(client: TestClient) -> None:
    """Every script the page loads is one of the dashboard's own assets (no CDN), each is served, and
    the vendored builds are the versions and bytes scripts/vendor_js.sh recorded."""
    page = client.get("/dashboard").text
    scripts = re.findall(r'<script src="([^"]+)"', page)
    assert sorted(scripts) == sorted(f"/dashboard/static/{n}" for n in STATIC_FILES if n.endswith(".js"))
    assert not [u for u in re.findall(r'(?:src|href)="([^"]+)"', page) if "//" in u]  # nothing external
    for name, media_type in STATIC_FILES.items():
        r = client.get(f"/dashboard/static/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(media_type), name
    pinned = dict(line.split(" ", 1) for line in (STATIC / "vendor.txt").read_text().splitlines())
    script = (STATIC.parents[1] / "scripts" / "vendor_js.sh").read_text()
    for pkg, var in (("vega", "VEGA"), ("vega-lite", "VEGA_LITE"), ("vega-embed", "VEGA_EMBED")):
        version, sha = pinned[pkg].split()
        assert f"{var}={version}\n" in script
        build = (STATIC / f"{pkg}.min.js").read_bytes()
        assert hashlib.sha256(build).hexdigest() == sha, pkg
        assert f'"{version}"'.encode() in build and b"sourceMappingURL" not in build
        assert (
            b"Redistribution and use in source and binary forms" in (STATIC / f"{pkg}.LICENSE").read_bytes()
        )
    # every chart the pages name is one that charts.js or charts_library.js defines
    js = CHART_JS.read_text() + (STATIC / "charts_library.js").read_text()
    exported = re.search(r"window\.sdpCharts = \{(.*?)util:", js, re.S).group(1)
    names = set(re.findall(r"(\w+): \1\b", exported)) | set(re.findall(r"charts\.(\w+) = \1;", js))
    assert names == set(CHARTS)


def test_data_endpoints_are_in_openapi(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for name in API:
        op = spec["paths"][f"/dashboard/api/{name}"]["get"]
        ref = op["responses"]["200"]["content"]["application/json"]["schema"]["$ref"]
        assert ref.rsplit("/", 1)[-1] in spec["components"]["schemas"]


def test_loss_history_is_thinned() -> None:
    from service.dashboard.jobs import thin

    pts = list(range(5000))
    out = thin(pts, 300)
    assert len(out) == 300 and out[0] == 0 and out[-1] == 4999 and out == sorted(out)
