"""sdp.client.Client against the real app: act is deterministic per seed, errors map to APIError."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from sdp.client import APIError, Client, ServiceUnreachable
from tests.cli.conftest import TOKEN, Learned, Served, free_port
from tests.cli.test_cli import LIFT_OBS


def obs_history(value: float = 0.1, frames: int = 2) -> dict[str, np.ndarray]:
    return {k: np.full((frames, d), value, np.float32) for k, d in LIFT_OBS.items()}


@pytest.fixture
def client(served: Served) -> Iterator[Client]:
    with Client(served.url) as c:
        yield c


def test_health_and_task(client: Client, learned: Learned) -> None:
    assert client.health()["status"] == "ok"
    info = client.task("lift")
    assert info["version"] == 1 and info["n_obs_steps"] == 2 and info["n_action_steps"] == 8
    assert [t["name"] for t in client.tasks()] == ["lift"]
    usage = client.usage("lift")
    assert usage["version"] == 1 and usage["layers"] and usage["layers"][0]["experts"]


def test_act_with_a_seed_gives_the_same_actions_twice(client: Client, learned: Learned) -> None:
    first = client.act("lift", obs_history(), seed=7)
    second = client.act("lift", obs_history(), seed=7)
    other = client.act("lift", obs_history(), seed=8)
    assert first.shape == (8, 7) and first.dtype == np.float32
    np.testing.assert_array_equal(first, second)
    assert not np.array_equal(first, other)


def test_act_takes_single_frames_and_extra_keys(client: Client, learned: Learned) -> None:
    single = {k: v[0] for k, v in obs_history().items()}  # (D,) each: repeated To times
    single["object-state"] = single.pop("object")  # robosuite's name for it
    single["robot0_joint_pos"] = np.zeros(7)  # not used by the task: ignored
    np.testing.assert_array_equal(
        client.act("lift", single, seed=1), client.act("lift", obs_history(), seed=1)
    )


def test_errors_map_to_api_error(client: Client, learned: Learned) -> None:
    with pytest.raises(APIError) as e:
        client.task("nope")
    assert e.value.status == 404
    assert str(e.value) == "404 unknown task 'nope'"
    bad = obs_history()
    bad["object"] = np.zeros((2, 9))
    with pytest.raises(APIError) as e:
        client.act("lift", bad)
    assert e.value.status == 422 and e.value.field == "obs.object"
    assert str(e.value).startswith("422 obs['object'] must be the last 2 frames of 10 numbers each")
    assert "\n" not in str(e.value)
    with pytest.raises(APIError) as e:
        client.job("no-such-job")
    assert e.value.status == 404
    with pytest.raises(APIError) as e:
        client.learn("x", "0" * 64)  # a dataset id that was never uploaded
    assert e.value.status == 404


def test_upload_is_content_addressed(client: Client, learned: Learned) -> None:
    first = client.upload_dataset(learned.dataset)
    again = client.upload_dataset(learned.dataset)
    assert first["id"] == again["id"] and len(first["id"]) == 64
    assert first["n_demos"] == 2 and first["obs_keys"]["object"] == 10 and first["action_dim"] == 7


def test_wait_for_a_job_with_progress(client: Client, learned: Learned) -> None:
    job_id = next(j["id"] for j in client.jobs(task="lift") if j["kind"] == "learn")
    seen: list[str] = []
    job = client.job(job_id, wait=True, progress=lambda j: seen.append(j["status"]))
    assert job["status"] == "succeeded" and seen == ["succeeded"]
    assert job["result"]["version"] == 1


def test_token_is_sent_as_bearer(token_url: str) -> None:
    with Client(token_url, token=None) as anonymous, pytest.raises(APIError) as e:
        anonymous.set_alias("lift", 1)
    assert e.value.status == 401 and e.value.field == "Authorization"
    with Client(token_url, token=TOKEN) as authorized, pytest.raises(APIError) as e:
        authorized.set_alias("lift", 1)
    assert e.value.status == 404  # past auth: the task does not exist


def test_environment_gives_url_and_token(monkeypatch: pytest.MonkeyPatch, token_url: str) -> None:
    monkeypatch.setenv("SDP_URL", token_url)
    monkeypatch.setenv("SDP_TOKEN", TOKEN)
    with Client() as c, pytest.raises(APIError) as e:
        c.set_alias("lift", 1)
    assert c.url == token_url and e.value.status == 404


def test_unreachable_service_names_the_url() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    with Client(url) as c, pytest.raises(ServiceUnreachable) as e:
        c.tasks()
    assert url in str(e.value) and isinstance(e.value, ConnectionError)
