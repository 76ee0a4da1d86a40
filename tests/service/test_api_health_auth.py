"""Health, readiness, metrics, and bearer-token auth."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.registry import Registry
from service.settings import Settings
from tests.service.fixtures import demos_hdf5


def test_healthz_and_readyz(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json() == {"status": "ok", "checks": {"database": "ok", "broker": "ok"}}


def test_readyz_names_a_broker_that_is_down(settings: Settings) -> None:
    down = settings.model_copy(update={"broker_url": "redis://127.0.0.1:1/0"})
    with TestClient(create_app(down)) as c:
        r = c.get("/readyz")
        assert r.status_code == 503
        body = r.json()
        assert body["status"] == "unavailable" and body["checks"]["database"] == "ok"
        assert (
            body["checks"]["broker"].startswith("unavailable") and "127.0.0.1:1" in body["checks"]["broker"]
        )
        # a job that cannot be queued is a 503 (a server-side fault), and is marked failed
        sha = c.post("/datasets", files={"file": ("a.hdf5", demos_hdf5(0))}).json()["id"]
        r = c.post("/tasks/a/learn", json={"dataset": sha})
        assert r.status_code == 503 and "not queued" in r.json()["detail"]
        job = c.get(f"/jobs/{r.json()['job_id']}").json()
        assert job["status"] == "failed" and "broker" in job["error"]
        assert c.post("/tasks/a/learn", json={"dataset": sha}).status_code == 503  # the lock was released


def test_readyz_names_a_database_that_is_down(settings: Settings, tmp_path) -> None:  # noqa: ANN001
    down = settings.model_copy(
        update={"database_url": "postgresql+psycopg://nobody@127.0.0.1:1/none?connect_timeout=1"}
    )
    with TestClient(create_app(down)) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["checks"]["database"].startswith("unavailable")
        assert c.get("/healthz").status_code == 200


def test_metrics(populated: Registry, client: TestClient) -> None:
    spec = client.get("/tasks/a").json()
    obs = {k: [0.0] * d for k, d in spec["obs_keys"].items()}
    for seed in range(3):
        assert client.post("/policy/a/act", json={"obs": obs, "seed": seed}).status_code == 200
    client.get("/tasks/zzz")
    populated.create_job("evaluate", "a", {})
    text = client.get("/metrics").text
    assert (
        'sdp_http_request_duration_seconds_count{method="POST",route="/policy/{task}/act",status="200",task="a"} 3.0'
        in text
    )
    assert 'route="/tasks/{name}",status="404",task=""' in text
    assert 'sdp_jobs{status="queued"} 1.0' in text
    assert 'sdp_batch_size_count{task="a"} 3.0' in text
    assert "sdp_policy_cache_misses_total 1.0" in text and "sdp_policy_cache_hits_total 2.0" in text


@pytest.fixture
def secured(settings: Settings) -> Settings:
    return settings.model_copy(update={"api_tokens": ["s3cret", "other"]})


def test_mutating_calls_need_a_token(populated: Registry, secured: Settings) -> None:
    with TestClient(create_app(secured)) as c:
        calls = [
            ("post", "/datasets", {"files": {"file": ("a.hdf5", b"x")}}),
            ("post", "/tasks/a/learn", {"json": {"dataset": "x"}}),
            ("put", "/tasks/a/alias", {"json": {"version": 1}}),
            ("post", "/tasks/a/evaluate", {"json": {}}),
            ("post", "/jobs/x/cancel", {}),
        ]
        for method, path, kw in calls:
            r = getattr(c, method)(path, **kw)
            assert r.status_code == 401, (path, r.text)
            assert r.json()["field"] == "Authorization" and r.headers["www-authenticate"] == "Bearer"
            r = getattr(c, method)(path, headers={"Authorization": "Bearer wrong"}, **kw)
            assert r.status_code == 403, (path, r.text)
            r = getattr(c, method)(path, headers={"Authorization": "Basic czNjcmV0"}, **kw)
            assert r.status_code == 401, (path, r.text)
        ok = c.put("/tasks/a/alias", json={"version": 1}, headers={"Authorization": "Bearer other"})
        assert ok.status_code == 200
        # reads and /act stay open
        assert c.get("/tasks").status_code == 200 and c.get("/jobs").status_code == 200
        obs = {k: [0.0] * d for k, d in c.get("/tasks/a").json()["obs_keys"].items()}
        assert c.post("/policy/a/act", json={"obs": obs}).status_code == 200


def test_protect_act(populated: Registry, secured: Settings) -> None:
    with TestClient(create_app(secured.model_copy(update={"protect_act": True}))) as c:
        obs = {k: [0.0] * d for k, d in c.get("/tasks/a").json()["obs_keys"].items()}
        assert c.post("/policy/a/act", json={"obs": obs}).status_code == 401
        assert (
            c.post("/policy/a/act", json={"obs": obs}, headers={"Authorization": "Bearer x"}).status_code
            == 403
        )
        r = c.post("/policy/a/act", json={"obs": obs}, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 200


def test_tokens_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDP_API_TOKENS", " a, b ,,c")
    monkeypatch.setenv("SDP_PROTECT_ACT", "1")
    monkeypatch.setenv("SDP_MAX_UPLOAD_MB", "5")
    s = Settings()
    assert s.api_tokens == ["a", "b", "c"] and s.protect_act and s.max_upload_bytes == 5 * 2**20
