"""The `sdp` client commands against a real `sdp serve` (with its worker), and their errors: each API
error class (401, 403, 404, 422, unreachable) is one line on stderr and a non-zero exit code."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import sdp
from sdp.client import Client
from service.cli import app
from service.cli.client_cmds import served_note
from tests.cli.conftest import TOKEN, Learned, Served, free_port, run_cli

LIFT_OBS = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def error_line(stderr: str) -> str:
    """The whole of stderr, which must be exactly one line."""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one error line, got:\n{stderr}"
    assert "Traceback" not in stderr
    return lines[0]


# -- the happy path ------------------------------------------------------------------------------


def test_learn_uploads_trains_and_reports_the_version(learned: Learned) -> None:
    out = learned.result.stdout
    assert "uploaded lift.hdf5: 2 demos" in out
    assert "queued job" in out and "mode base" in out
    assert "lift: version 1 (base stage)" in out and "now served" in out
    assert "parameters: total " in out and "active " in out and "trainable " in out
    assert "% of total)" in out  # the trainable share, as transfer users look for it


def test_tasks_and_task(served: Served, learned: Learned) -> None:
    res = run_cli("tasks", "--url", served.url)
    assert res.exit_code == 0 and "lift" in res.stdout and "Lift" in res.stdout
    res = run_cli("tasks", "--json", "--url", served.url)
    (task,) = json.loads(res.stdout)
    assert task["name"] == "lift" and task["version"] == 1 and task["obs_keys"] == LIFT_OBS
    res = run_cli("task", "lift", "--url", served.url)
    assert res.exit_code == 0
    assert "serves version 1" in res.stdout and "To=2" in res.stdout and "base" in res.stdout


def test_jobs_and_job(served: Served, learned: Learned) -> None:
    res = run_cli("jobs", "--json", "--task", "lift", "--url", served.url)
    learn = next(j for j in json.loads(res.stdout) if j["kind"] == "learn")
    assert learn["status"] == "succeeded" and learn["progress"]["step"] == 6
    res = run_cli("jobs", "--url", served.url)
    assert res.exit_code == 0 and learn["id"] in res.stdout  # the whole id, never truncated
    res = run_cli("job", learn["id"], "--url", served.url)
    assert res.exit_code == 0
    assert "learn lift, succeeded" in res.stdout and "version 1 (base stage)" in res.stdout


def test_export_writes_a_bundle_that_runs_offline(served: Served, learned: Learned, tmp_path: Path) -> None:
    out = tmp_path / "lift.sdp.zip"
    res = run_cli("export", "lift", "--out", str(out), "--url", served.url)
    assert res.exit_code == 0, res.output
    assert f"wrote lift bundle to {out}" in res.stdout
    policy = sdp.load_bundle(out)
    actions = policy({k: np.zeros((2, d), np.float32) for k, d in LIFT_OBS.items()})
    assert actions.shape == (8, 7)


def test_act_prints_actions_and_is_deterministic_per_seed(
    served: Served, learned: Learned, tmp_path: Path
) -> None:
    obs = tmp_path / "obs.json"
    obs.write_text(json.dumps({k: [[0.1] * d, [0.2] * d] for k, d in LIFT_OBS.items()}))
    first = run_cli("act", "lift", "--obs", str(obs), "--seed", "3", "--url", served.url)
    second = run_cli("act", "lift", "--obs", str(obs), "--seed", "3", "--url", served.url)
    assert first.exit_code == 0, first.output
    a, b = json.loads(first.stdout), json.loads(second.stdout)
    assert a["version"] == 1 and np.asarray(a["actions"]).shape == (8, 7)
    assert a["actions"] == b["actions"]


def test_alias_pins_a_version(served: Served, learned: Learned) -> None:
    def task() -> dict:
        return json.loads(run_cli("task", "lift", "--json", "--url", served.url).stdout)

    res = run_cli("alias", "lift", "1", "--pin", "--url", served.url)
    assert res.exit_code == 0, res.output
    assert "lift now serves version 1 (was 1); pinned: new versions will not move it" in res.stdout
    assert task()["pinned"] is True
    assert json.loads(run_cli("tasks", "--json", "--url", served.url).stdout)[0]["pinned"] is True
    assert "(pinned: new versions do not move it)" in run_cli("task", "lift", "--url", served.url).stdout
    for args in (["--no-pin"], []):  # --no-pin is the default: setting the alias unpins it
        res = run_cli("alias", "lift", "1", *args, "--url", served.url)
        assert res.exit_code == 0 and "; the next version will move it" in res.stdout
        assert task()["pinned"] is False


def test_learn_says_when_a_pinned_alias_keeps_the_new_version_unserved() -> None:
    assert served_note({"name": "lift", "version": 2, "pinned": False}, 2) == "now served"
    assert served_note({"name": "lift", "version": 1, "pinned": True}, 2) == (
        "not served: lift is pinned to version 1 (sdp alias to move it)"
    )


def test_evaluate_prints_the_success_rate_with_its_interval(served: Served, learned: Learned) -> None:
    res = run_cli("evaluate", "lift", "--episodes", "1", "--max-steps", "8", "--url", served.url)
    assert res.exit_code == 0, res.output
    assert "queued evaluation job" in res.stdout
    assert "lift v1: success rate 0.0% (0/1 episodes), 95% interval 0.0-79.3%" in res.stdout


# -- errors: one line, non-zero exit ---------------------------------------------------------------


def test_404_unknown_task(served: Served) -> None:
    res = run_cli("task", "nope", "--url", served.url)
    assert res.exit_code == 1
    assert error_line(res.stderr) == "error: 404 unknown task 'nope'"
    res = run_cli("evaluate", "nope", "--url", served.url)
    assert res.exit_code == 1 and error_line(res.stderr).startswith("error: 404 ")


def test_422_names_the_field(served: Served, learned: Learned, tmp_path: Path) -> None:
    obs = tmp_path / "bad.json"
    frames = {k: [[0.0] * d] * 2 for k, d in LIFT_OBS.items()}
    frames["object"] = [[0.0] * 9] * 2
    obs.write_text(json.dumps(frames))
    res = run_cli("act", "lift", "--obs", str(obs), "--url", served.url)
    assert res.exit_code == 1
    line = error_line(res.stderr)
    assert line.startswith("error: 422 obs['object'] must be the last 2 frames of 10 numbers each"), line
    assert "got shape [2, 9]" in line
    res = run_cli("alias", "lift", "99", "--url", served.url)
    assert res.exit_code == 1
    assert error_line(res.stderr) == "error: 404 task 'lift' has no version 99; it has [1]"


def test_401_without_a_token_and_403_with_a_wrong_one(token_url: str, lift_hdf5: Path) -> None:
    res = run_cli("learn", "lift", "--dataset", str(lift_hdf5), "--url", token_url, env={"SDP_TOKEN": None})
    assert res.exit_code == 1
    assert error_line(res.stderr) == (
        "error: 401 this call needs an API token: send 'Authorization: Bearer <token>'"
    )
    res = run_cli("learn", "lift", "--dataset", str(lift_hdf5), "--url", token_url, "--token", "wrong")
    assert res.exit_code == 1
    assert error_line(res.stderr) == "error: 403 the API token is not valid"
    # reads need no token; SDP_TOKEN is sent when it is set
    assert run_cli("tasks", "--url", token_url, env={"SDP_TOKEN": None}).exit_code == 0
    res = run_cli("alias", "lift", "1", "--url", token_url, env={"SDP_TOKEN": TOKEN})
    assert error_line(res.stderr) == "error: 404 unknown task 'lift'"  # authorized, then not found


def test_unreachable_service_names_the_url() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    res = run_cli("tasks", "--url", url)
    assert res.exit_code == 1
    line = error_line(res.stderr)
    assert line.startswith(f"error: cannot reach the sdp service at {url}: ")


def test_missing_dataset_file(served: Served, tmp_path: Path) -> None:
    res = run_cli("learn", "lift", "--dataset", str(tmp_path / "nope.hdf5"), "--url", served.url)
    assert res.exit_code == 1
    assert error_line(res.stderr) == f"error: dataset file {tmp_path / 'nope.hdf5'} does not exist"


# -- help ------------------------------------------------------------------------------------------

CLIENT_COMMANDS = ["learn", "evaluate", "jobs", "job", "cancel", "tasks", "task", "alias", "export", "act"]


@pytest.mark.parametrize("command", ["serve", *CLIENT_COMMANDS])
def test_every_command_explains_itself(command: str) -> None:
    res = run_cli(command, "--help")
    assert res.exit_code == 0
    assert "Example" in res.stdout
    assert f"sdp {command}" in res.stdout


def test_every_option_has_help() -> None:
    import typer.main

    group = typer.main.get_group(app)
    for name in ["serve", *CLIENT_COMMANDS]:
        for param in group.commands[name].params:
            assert getattr(param, "help", None) or param.param_type_name == "argument", (name, param.name)


def test_ctrl_c_offers_to_cancel_the_job(served: Served, learned: Learned) -> None:
    """Ctrl-C while following stops following, asks, and (on "y") cancels the job; exit code 130."""
    argv = [sys.executable, "-c", "from service.cli import main; main()", "learn", "ctrlc"]
    argv += ["--dataset", str(learned.dataset), "--steps", "100000", "--url", served.url]
    proc = subprocess.Popen(
        argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdin is not None
    line = ""
    while "queued job" not in line:
        line = proc.stdout.readline()
        assert line or proc.poll() is None, proc.stderr.read() if proc.stderr else ""
    job_id = line.split("queued job ", 1)[1].split()[0]
    time.sleep(3.0)  # following now (on a loaded 2-core box the CLI can take a while to get there)
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate("y\n", timeout=180)
    except subprocess.TimeoutExpired as timed_out:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(
            f"the CLI did not exit after Ctrl-C and 'y'.\nstdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}"
        ) from timed_out
    assert proc.returncode == 130, err
    assert "Cancel the job?" in out and f"cancel requested: job {job_id}" in out
    with Client(served.url) as client:
        job = client.job(job_id, wait=True, timeout=120)
    assert job["status"] == "cancelled"


def test_demos_generate_spreads_episodes_over_object_seeds(tmp_path: Path) -> None:
    """--object-seeds 2: the two demos come from two envs, so Lift's cube (sized when robosuite builds
    an env) differs between them; more object seeds than episodes is refused, naming the option."""
    from sdp.data.robomimic import read_demos
    from tests.sdp.sim.test_scripted import _cube_size

    out = tmp_path / "lift.hdf5"
    res = run_cli(
        "demos", "generate", "--task", "lift", "--episodes", "2", "--object-seeds", "2", "--out", str(out)
    )
    assert res.exit_code == 0, res.output
    first, second = read_demos(out).episodes
    assert _cube_size(first.model_file) != _cube_size(second.model_file)
    res = run_cli(
        "demos", "generate", "--task", "lift", "--episodes", "2", "--object-seeds", "3", "--out", str(out)
    )
    assert res.exit_code == 2 and "--object-seeds" in res.output and "object_seeds must be" in res.output
