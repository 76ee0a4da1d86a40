"""A corrupted blob is refused with a clear 5xx naming the artifact; tasks that do not use it serve."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import text

from service.registry import ArtifactIntegrityError, Registry

# (sql selecting the blob to corrupt, the label sdp gives it, the task that breaks, the one that serves)
TARGETS = [
    ("SELECT blob_sha FROM experts WHERE layer = 0 AND expert_id = 4", "expert L0/#4", "b", "a"),
    ("SELECT router_sha FROM router_versions WHERE task = 'a'", "router of task 'a'", "a", "b"),
    ("SELECT normalizer_sha FROM router_versions WHERE task = 'b'", "normalizer of task 'b'", "b", "a"),
]


def corrupt(registry: Registry, select_sha: str) -> None:
    """Flip one byte of a stored blob with raw SQL, as disk or operator damage would."""
    with registry.engine.begin() as conn:
        sha = conn.execute(text(select_sha)).scalar_one()
        data = bytearray(
            conn.execute(text("SELECT data FROM blobs WHERE sha256 = :s"), {"s": sha}).scalar_one()
        )
        data[-3] ^= 0x20
        conn.execute(text("UPDATE blobs SET data = :d WHERE sha256 = :s"), {"d": bytes(data), "s": sha})


def obs_for(client: TestClient, task: str) -> dict[str, Any]:
    return {k: [0.1] * d for k, d in client.get(f"/tasks/{task}").json()["obs_keys"].items()}


@pytest.mark.parametrize(("select_sha", "label", "broken", "healthy"), TARGETS)
def test_a_corrupted_blob_is_refused_and_named(
    populated: Registry, client: TestClient, select_sha: str, label: str, broken: str, healthy: str
) -> None:
    corrupt(populated, select_sha)
    for _ in range(2):  # nothing is cached for the broken task: every request is refused
        r = client.post(f"/policy/{broken}/act", json={"obs": obs_for(client, broken), "seed": 0})
        assert r.status_code == 500, r.text
        body = r.json()
        assert body["artifact"] == label
        assert label in body["detail"] and "sha256 mismatch" in body["detail"]
    ok = client.post(f"/policy/{healthy}/act", json={"obs": obs_for(client, healthy), "seed": 0})
    assert ok.status_code == 200, ok.text
    r = client.get(f"/tasks/{broken}/export")
    assert r.status_code == 500 and r.json()["artifact"] == label
    assert client.get(f"/tasks/{healthy}/export").status_code == 200
    with pytest.raises(ArtifactIntegrityError, match="sha256 mismatch"):
        populated.task_policy(broken)
    metrics = client.get("/metrics").text
    assert f'sdp_artifact_integrity_failures_total{{task="{broken}"}} 2.0' in metrics
