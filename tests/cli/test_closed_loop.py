"""examples/closed_loop.py against the served (barely trained) lift policy: it runs the robot side of
the loop over HTTP and prints a success line. The policy fails the task; only the loop is checked."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.cli.conftest import Learned, Served

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "closed_loop.py"


def run_example(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("SDP_URL", "SDP_TOKEN")}
    return subprocess.run(
        [sys.executable, str(EXAMPLE), *args], capture_output=True, text=True, timeout=300, env=env
    )


def test_closed_loop_runs_episodes_and_prints_the_success_rate(served: Served, learned: Learned) -> None:
    from sdp.seeding import episode_seed

    args = ("--task", "lift", "--episodes", "2", "--max-steps", "10", "--seed", "5", "--url", served.url)
    res = run_example(*args)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert lines[0].startswith(f"lift v1 on Lift via {served.url}: To=2, Ta=8")
    # the evaluator's env seeds, so the success rate estimates what `sdp evaluate --seed 5` does
    assert lines[1].startswith(f"episode 1/2 (env seed {episode_seed(5, 0)}): failure after 10 steps")
    assert lines[2].startswith(f"episode 2/2 (env seed {episode_seed(5, 1)}): failure after 10 steps")
    assert lines[-1].startswith(
        "lift: success rate 0.0% (0/2 episodes), 95% interval 0.0-65.8%; /act latency"
    )


def test_closed_loop_reports_an_unknown_task_in_one_line(served: Served) -> None:
    res = run_example("--task", "nope", "--url", served.url)
    assert res.returncode == 1
    assert res.stderr.strip() == "error: 404 unknown task 'nope'"


def test_closed_loop_help() -> None:
    res = run_example("--help")
    assert res.returncode == 0 and "--episodes" in res.stdout and "Wilson 95%" in res.stdout
