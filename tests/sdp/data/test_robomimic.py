import io
import json
import re
import tracemalloc

import h5py
import numpy as np
import pytest

from sdp.data.robomimic import read_demos, split_train_valid, write_demos
from sdp.data.robosuite_raw import convert_raw
from sdp.data.types import DatasetError, DemoSet, Episode
from tests.sdp.data.hostile import HOSTILE, SECRET, make_hostile


def _episode(t=5, obs_dim=3, action_dim=7, name=""):
    rng = np.random.default_rng(t)
    return Episode(
        obs={
            "object": rng.normal(size=(t, obs_dim)).astype(np.float32),
            "robot0_eef_pos": rng.normal(size=(t, 3)),
        },
        actions=rng.uniform(-1, 1, size=(t, action_dim)).astype(np.float32),
        rewards=np.r_[np.zeros(t - 1), 1.0],
        dones=np.r_[np.zeros(t - 1), 1],
        states=rng.normal(size=(t, 9)),
        name=name,
    )


def _demoset(n=4):
    return DemoSet(
        episodes=[_episode(5 + i) for i in range(n)], env_args={"env_name": "Lift", "env_kwargs": {}}
    )


@pytest.fixture
def good_file(tmp_path):
    path = tmp_path / "good.hdf5"
    write_demos(path, _demoset())
    return path


def test_write_then_read_round_trips(good_file):
    with h5py.File(good_file) as f:
        assert f["data"].attrs["total"] == 5 + 6 + 7 + 8
        assert json.loads(f["data"].attrs["env_args"])["env_name"] == "Lift"
        assert f["data/demo_2"].attrs["num_samples"] == 7
        assert f["data/demo_0/obs/object"].dtype == np.float32
        train = [m.decode() for m in f["mask/train"][()]]
        valid = [m.decode() for m in f["mask/valid"][()]]
        assert f["mask/valid"].dtype.kind == "S"
    assert sorted(train + valid) == ["demo_0", "demo_1", "demo_2", "demo_3"] and len(valid) == 1
    demos = read_demos(good_file)
    src = _demoset()
    assert len(demos.episodes) == 4 and demos.n_samples == src.n_samples
    assert demos.obs_dims == {"object": 3, "robot0_eef_pos": 3} and demos.action_dim == 7
    for a, b in zip(demos.episodes, src.episodes, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_allclose(a.obs["robot0_eef_pos"], b.obs["robot0_eef_pos"], rtol=1e-6)
        np.testing.assert_array_equal(a.states, b.states)
        assert a.obs["robot0_eef_pos"].dtype == np.float32
    assert demos.masks == {"train": train, "valid": valid}


def test_read_accepts_file_objects_aliases_and_selects_keys(good_file):
    with open(good_file, "rb") as fh:
        demos = read_demos(fh, obs_keys=["object-state"], action_dim=7)
    assert list(demos.episodes[0].obs) == ["object"]
    demos = read_demos(io.BytesIO(good_file.read_bytes()))
    assert demos.action_dim == 7


def test_object_state_in_file_is_read_as_object_and_1d_obs_become_columns(tmp_path):
    path = tmp_path / "alias.hdf5"
    with h5py.File(path, "w") as f:
        g = f.create_group("data/demo_0")
        g.create_dataset("obs/object-state", data=np.ones((4, 2)))
        g.create_dataset("obs/gripper", data=np.arange(4.0))
        g.create_dataset("obs/agentview_image", data=np.zeros((4, 8, 8, 3), dtype=np.uint8))
        g.create_dataset("actions", data=np.zeros((4, 7)))
    demos = read_demos(path)
    ep = demos.episodes[0]
    assert set(ep.obs) == {"object", "gripper"} and ep.images == {}  # low-dim obs; frames not read
    assert ep.obs["gripper"].shape == (4, 1) and ep.obs["object"].dtype == np.float32
    assert demos.env_args == {} and demos.masks == {}
    assert demos.image_shapes == {"agentview_image": (8, 8, 3)}  # checked, see test_images.py
    named = read_demos(path, obs_keys=["agentview_image"]).episodes[0]
    assert named.obs == {} and named.images["agentview_image"].shape == (4, 8, 8, 3)
    with h5py.File(path, "a") as f:
        f["data/demo_0/obs"].create_dataset("agentview_depth", data=np.zeros((4, 8, 8, 1), dtype=np.float32))
    with pytest.raises(DatasetError, match="low-dimensional") as err:
        read_demos(path, obs_keys=["agentview_depth"])
    assert err.value.field == "data/demo_0/obs/agentview_depth"


def test_split_is_seeded_and_keeps_one_valid():
    names = [f"demo_{i}" for i in range(20)]
    a = split_train_valid(names, 0.1, seed=0)
    assert len(a["valid"]) == 2 and len(a["train"]) == 18
    assert a == split_train_valid(names, 0.1, seed=0) and a != split_train_valid(names, 0.1, seed=1)
    assert (
        split_train_valid(names[:3], 0.1)["valid"] != [] and split_train_valid(names[:1], 0.5)["valid"] == []
    )
    assert split_train_valid(names, 0.0)["valid"] == []


def test_write_rejects_inconsistent_episodes(tmp_path):
    bad = _episode()
    bad.obs["object"] = bad.obs["object"][:-1]
    with pytest.raises(DatasetError) as err:
        write_demos(tmp_path / "x.hdf5", DemoSet(episodes=[bad]))
    assert err.value.field == "episodes[0].obs.object"
    with pytest.raises(DatasetError):
        write_demos(tmp_path / "y.hdf5", DemoSet(episodes=[]))


# -- malformed files: each gets its own specific error ----------------------------------------------


def _edit(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)
    return path


def _nan(f):
    f["data/demo_1/obs/object"][2, 0] = np.nan


def _inf(f):
    f["data/demo_1/actions"][0, 3] = np.inf


def _short_obs(f):
    data = f["data/demo_2/obs/robot0_eef_pos"][()]
    del f["data/demo_2/obs/robot0_eef_pos"]
    f["data/demo_2/obs"].create_dataset("robot0_eef_pos", data=data[:-2])


def _short_rewards(f):
    del f["data/demo_0/rewards"]
    f["data/demo_0"].create_dataset("rewards", data=np.zeros(2))


def _no_demos(f):
    for k in list(f["data"]):
        del f["data"][k]


def _raw_layout(f):
    del f["data/demo_0/obs"]


def _other_dims(f):
    del f["data/demo_3/obs/object"]
    f["data/demo_3/obs"].create_dataset("object", data=np.zeros((8, 5), dtype=np.float32))


def _bad_env_args(f):
    f["data"].attrs["env_args"] = "{not json"


def _num_samples(f):
    f["data/demo_1"].attrs["num_samples"] = 99


@pytest.mark.parametrize(
    ("edit", "kwargs", "field", "message"),
    [
        (
            lambda f: f["data/demo_0/obs/object"].attrs.create("x", 1),
            {"obs_keys": ["gripper"]},
            "data/demo_0/obs/gripper",
            "missing",
        ),
        (lambda f: f.__delitem__("data"), {}, "data", "no 'data' group"),
        (_no_demos, {}, "data", "no demonstrations"),
        (lambda f: f.__delitem__("data/demo_1/actions"), {}, "data/demo_1/actions", "no actions"),
        (_raw_layout, {}, "data/demo_0/obs", "convert_raw"),
        (_short_obs, {}, "data/demo_2/obs/robot0_eef_pos", "5 steps but actions have 7"),
        (_short_rewards, {}, "data/demo_0/rewards", "2 rows"),
        (_nan, {}, "data/demo_1/obs/object", "NaN"),
        (_inf, {}, "data/demo_1/actions", "NaN or infinite"),
        (lambda f: None, {"action_dim": 10}, "data/demo_0/actions", "expected 10"),
        (_other_dims, {}, "data/demo_3/obs/object", "dims"),
        (_bad_env_args, {}, "data.attrs/env_args", "JSON"),
        (_num_samples, {}, "data/demo_1.attrs/num_samples", "num_samples=99"),
    ],
)
def test_malformed_files_raise_specific_errors(good_file, edit, kwargs, field, message):
    _edit(good_file, edit)
    with pytest.raises(DatasetError, match=message) as err:
        read_demos(good_file, **kwargs)
    assert err.value.field == field


def test_not_hdf5_empty_and_missing_files(tmp_path):
    text = tmp_path / "demo.hdf5"
    text.write_text("this is not a dataset\n")
    with pytest.raises(DatasetError, match="not an HDF5 file") as err:
        read_demos(text)
    assert err.value.field == "file"
    empty = tmp_path / "empty.hdf5"
    empty.write_bytes(b"")
    with pytest.raises(DatasetError, match="empty") as err:
        read_demos(empty)
    assert err.value.field == "file"
    with pytest.raises(DatasetError, match="empty"):
        read_demos(io.BytesIO(b""))
    with pytest.raises(DatasetError, match="not an HDF5"):
        read_demos(io.BytesIO(b"PK\x03\x04 zip file"))
    with pytest.raises(DatasetError, match="no such file"):
        read_demos(tmp_path / "nope.hdf5")
    with pytest.raises(DatasetError, match="cannot read") as err:
        read_demos(tmp_path)  # a directory
    assert err.value.field == "file"
    truncated = tmp_path / "truncated.hdf5"
    write_demos(truncated, _demoset())
    truncated.write_bytes(truncated.read_bytes()[:600])
    with pytest.raises(DatasetError) as err:
        read_demos(truncated)
    assert err.value.field in ("file", "data")


# -- generated and raw files (real simulation) ------------------------------------------------------


def test_generated_file_passes_validation(tmp_path):
    from sdp.sim.scripted import collect_demos

    demos, stats = collect_demos("lift", 2, seed=0, noise=0.05, jitter=0.5)
    assert stats.kept == 2
    path = tmp_path / "lift.hdf5"
    write_demos(path, demos)
    back = read_demos(
        path, obs_keys=["object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"], action_dim=7
    )
    assert back.obs_dims == {
        "object": 10,
        "robot0_eef_pos": 3,
        "robot0_eef_quat": 4,
        "robot0_gripper_qpos": 2,
    }
    assert back.env_args["env_name"] == "Lift"
    assert back.env_args["env_kwargs"]["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
    full = read_demos(path)
    assert "robot0_joint_acc" not in full.obs_dims and full.episodes[0].states.shape[1] > 30


def _write_raw(path, task, n_demos, steps):
    """Record demos the way robosuite's collect_human_demonstrations.py stores them."""
    from sdp.seeding import episode_seed
    from sdp.sim.envs import make_env
    from sdp.sim.scripted import make_scripted_policy

    env = make_env(task, seed=0)
    policy = make_scripted_policy(task, env.layout())
    live = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for d in range(n_demos):
            obs = env.reset(episode_seed(9, d))
            policy.reset()
            states, actions, frames = [], [], []
            for _ in range(steps):
                states.append(env.get_state())
                frames.append(obs)
                action = policy.act(obs)
                obs, _, _ = env.step(action)
                actions.append(action)
            g = data.create_group(f"demo_{d + 1}")  # robosuite counts from 1
            g.attrs["model_file"] = env.model_xml()
            g.create_dataset("states", data=np.array(states))
            g.create_dataset("actions", data=np.array(actions))
            live.append(frames)
        data.attrs["date"] = "1-1-2026"
        data.attrs["time"] = "0:0:0"
        data.attrs["repository_version"] = "1.5.2"
        data.attrs["env"] = env.env_name
        data.attrs["env_info"] = json.dumps(
            {
                "env_name": env.env_name,
                "robots": ["Panda"],
                "controller_configs": env.env_args["env_kwargs"]["controller_configs"],
            }
        )
    env.close()
    return live


def test_raw_states_and_actions_file_converts_by_replaying_states(tmp_path):
    raw, out = tmp_path / "raw.hdf5", tmp_path / "converted.hdf5"
    live = _write_raw(raw, "can", n_demos=2, steps=40)
    with pytest.raises(DatasetError, match="convert_raw"):
        read_demos(raw)
    converted = convert_raw(raw, out)
    demos = read_demos(out, action_dim=7)
    assert len(demos.episodes) == 2 and demos.env_args["env_name"] == "PickPlaceCan"
    with h5py.File(raw) as f_raw, h5py.File(out) as f_out:
        for i in range(2):
            np.testing.assert_array_equal(
                f_out[f"data/demo_{i}/states"][()], f_raw[f"data/demo_{i + 1}/states"][()]
            )
            assert (
                f_out[f"data/demo_{i}"].attrs["model_file"] == f_raw[f"data/demo_{i + 1}"].attrs["model_file"]
            )
    for ep, frames in zip(demos.episodes, live, strict=True):
        assert len(ep) == 40
        for key in (
            "object",
            "Can_pos",
            "Can_to_robot0_eef_pos",
            "robot0_eef_pos",
            "robot0_joint_vel",
            "robot0_gripper_qpos",
            "robot0_proprio-state",
        ):
            expected = np.stack([fr[key] for fr in frames])
            np.testing.assert_allclose(ep.obs[key], expected, atol=1e-5, err_msg=key)
    assert converted.episodes[0].rewards.shape == (40,)


# -- hostile files: refused before any data is read, naming the field --------------------------------

BUDGET = 64 * 2**20


@pytest.mark.parametrize("case", HOSTILE, ids=[c.name for c in HOSTILE])
def test_hostile_files_are_refused_naming_the_field(good_file, tmp_path, case):
    make_hostile(case, good_file, tmp_path / "server")
    with pytest.raises(DatasetError, match=re.escape(case.message)) as err:
        read_demos(good_file, max_bytes=BUDGET)
    assert err.value.field == case.field


def test_links_and_outside_storage_are_refused_even_without_a_budget(good_file, tmp_path):
    outside = {"soft link", "dangling link", "external link", "external raw storage", "virtual dataset"}
    for case in (c for c in HOSTILE if c.name in outside):
        path = tmp_path / f"{case.name}.hdf5"
        path.write_bytes(good_file.read_bytes())
        make_hostile(case, path, tmp_path / "server")
        with pytest.raises(DatasetError) as err:
            read_demos(io.BytesIO(path.read_bytes()))  # file objects are checked the same way
        assert err.value.field == case.field, case.name


def test_external_raw_storage_would_have_read_the_server_file(good_file, tmp_path):
    """The refused file is a real exploit: plain h5py reads the server's file into the dataset."""
    make_hostile(next(c for c in HOSTILE if c.name == "external raw storage"), good_file, tmp_path / "s")
    with h5py.File(good_file) as f:
        leaked = f["data/demo_0/obs/object"][()].ravel()
    np.testing.assert_array_equal(leaked, SECRET[: leaked.size])
    with pytest.raises(DatasetError, match="external raw files"):
        read_demos(good_file)


def test_oversized_dataset_is_refused_before_it_is_allocated(good_file, tmp_path):
    """80 MB declared in a few KB of file, against a 1 MiB budget: nothing near that is allocated."""
    with h5py.File(good_file, "a") as f:
        del f["data/demo_0/obs/object"]
        f["data/demo_0/obs"].create_dataset("object", shape=(5, 4_000_000), dtype="f4", chunks=(1, 4096))
    assert good_file.stat().st_size < 200_000
    tracemalloc.start()
    try:
        with pytest.raises(
            DatasetError, match="= 80,000,000 bytes, on top of the 156 bytes read before it, over"
        ) as err:
            read_demos(good_file, max_bytes=2**20)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert err.value.field == "data/demo_0/obs/object"
    assert peak < 8 * 2**20, f"the reader allocated {peak:,} bytes"


def test_the_budget_counts_every_array_read_from_the_file(good_file):
    """Each array is under the budget, all of them together are not: the one that crosses is named."""
    demos = read_demos(good_file)
    in_memory = sum(
        a.nbytes
        for ep in demos.episodes
        for a in [ep.actions, *ep.obs.values(), ep.rewards, ep.dones, ep.states]
        if a is not None
    )
    read_demos(good_file, max_bytes=in_memory + 10_000)  # arrays plus masks and attributes: fits
    with pytest.raises(DatasetError, match="on top of the") as err:
        read_demos(good_file, max_bytes=in_memory // 2)
    assert err.value.field.startswith("data/demo_")
    with pytest.raises(DatasetError, match="budget") as err:
        read_demos(good_file, max_bytes=0)
    assert err.value.field in ("data.attrs/total", "data/demo_0/actions")


def test_integer_counts_of_any_width_are_accepted(good_file):
    with h5py.File(good_file, "a") as f:
        f["data/demo_0"].attrs["num_samples"] = np.uint8(5)
        f["data/demo_1"].attrs["num_samples"] = np.array([6], dtype=np.int32)
        f["data"].attrs["total"] = np.int16(26)
    assert [len(ep) for ep in read_demos(good_file).episodes] == [5, 6, 7, 8]


def test_hard_link_cycles_nested_groups_and_null_datasets(good_file):
    with h5py.File(good_file, "a") as f:
        f["data/demo_0/loop"] = f["data"]  # a hard link to an ancestor: a cycle
        f["data/demo_0/obs"].create_group("nested").create_dataset("x", data=np.zeros((5, 2)))
        f["data/demo_2/obs/object"].attrs["note"] = "fine"
    demos = read_demos(good_file)  # terminates; the nested group is not an observation
    assert set(demos.episodes[0].obs) == {"object", "robot0_eef_pos"}
    with pytest.raises(DatasetError, match="must be a dataset") as err:
        read_demos(good_file, obs_keys=["nested"])
    assert err.value.field == "data/demo_0/obs/nested"
    with h5py.File(good_file, "a") as f:
        del f["data/demo_3/actions"]
        f["data/demo_3"].create_dataset("actions", data=h5py.Empty("f4"))
    with pytest.raises(DatasetError, match="null dataspace") as err:
        read_demos(good_file)
    assert err.value.field == "data/demo_3/actions"


def _extra_key(f):
    f["data/demo_2/obs"].create_dataset("extra", data=np.zeros((7, 1)))


def _scalar_obs(f):
    del f["data/demo_0/obs/object"]
    f["data/demo_0/obs"].create_dataset("object", data=1.0)


def _float_mask(f):
    del f["mask/train"]
    f["mask"].create_dataset("train", data=np.zeros(3))


def _deep_env_args(f):
    f["data"].attrs["env_args"] = "[" * 100_000


@pytest.mark.parametrize(
    ("edit", "field", "message"),
    [
        (_extra_key, "data/demo_2/obs", "different obs keys (['extra'])"),
        (_scalar_obs, "data/demo_0/obs/object", "got a scalar"),
        (_float_mask, "mask/train", "must hold strings"),
        (_deep_env_args, "data.attrs/env_args", "not valid JSON"),
    ],
)
def test_odd_layouts_are_refused_not_crashed_on(good_file, edit, field, message):
    _edit(good_file, edit)
    with pytest.raises(DatasetError, match=re.escape(message)) as err:
        read_demos(good_file)
    assert err.value.field == field
