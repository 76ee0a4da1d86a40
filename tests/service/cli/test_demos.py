import re

from typer.testing import CliRunner

from sdp.data.robomimic import read_demos
from service.cli import _register, app

_register()
runner = CliRunner()


def _plain(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def test_help_explains_every_option():
    res = runner.invoke(app, ["demos", "generate", "--help"], env={"COLUMNS": "200", "NO_COLOR": "1"})
    assert res.exit_code == 0, res.output
    out = _plain(res.output)
    for option in (
        "--task",
        "--episodes",
        "--out",
        "--seed",
        "--noise",
        "--jitter",
        "--max-steps",
        "--valid-fraction",
        "--workers",
    ):
        assert option in out
    assert "lift, can, square, stack" in out
    assert "demos" in _plain(runner.invoke(app, ["--help"]).output)


def test_generate_writes_a_valid_file(tmp_path):
    out = tmp_path / "lift.hdf5"
    res = runner.invoke(
        app, ["demos", "generate", "--task", "lift", "--episodes", "2", "--seed", "1", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    text = _plain(res.output)
    assert "kept 2/2 episodes" in text and "success rate 100.0%" in text and "wall time" in text
    demos = read_demos(out, obs_keys=["object", "robot0_eef_pos"], action_dim=7)
    assert len(demos.episodes) == 2 and demos.env_args["env_name"] == "Lift"


def test_two_workers_write_the_same_demos(tmp_path):
    files = {n: tmp_path / f"lift-w{n}.hdf5" for n in (1, 2)}
    for n, out in files.items():
        argv = ["demos", "generate", "--task", "lift", "--episodes", "2", "--seed", "1", "--out", str(out)]
        res = runner.invoke(app, [*argv, "--workers", str(n)])
        assert res.exit_code == 0, res.output
    keys = ["object", "robot0_eef_pos"]
    one, two = (read_demos(files[n], obs_keys=keys, action_dim=7) for n in (1, 2))
    assert [e.name for e in two.episodes] == [e.name for e in one.episodes]
    for a, b in zip(one.episodes, two.episodes, strict=True):
        assert (a.actions == b.actions).all() and all((a.obs[k] == b.obs[k]).all() for k in keys)


def test_unknown_task_is_a_usage_error(tmp_path):
    res = runner.invoke(app, ["demos", "generate", "--task", "juggle", "--out", str(tmp_path / "x.hdf5")])
    assert res.exit_code == 2
    assert "juggle" in _plain(res.output)
    assert not (tmp_path / "x.hdf5").exists()


def test_task_names_are_the_scripted_tasks():
    from sdp.sim.scripted import SCRIPTS
    from service.cli.demos import TASK_NAMES

    assert sorted(TASK_NAMES) == sorted(SCRIPTS)
