import numpy as np
import pytest

from sdp.seeding import episode_seed
from sdp.sim.envs import make_env
from sdp.sim.scripted import (
    DEFAULT_LAYOUTS,
    SCRIPTS,
    _hand_clearance,
    collect_demos,
    gripper_yaw,
    make_scripted_policy,
    mat_to_rotvec,
    quat_to_mat,
    rot_z,
    wrap,
    yaw_of,
)


def _rotvec_to_mat(v):
    a = np.linalg.norm(v)
    if a < 1e-12:
        return np.eye(3)
    k = v / a
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def test_rotation_helpers_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.normal(size=3)
        v *= rng.uniform(0, np.pi - 1e-3) / np.linalg.norm(v)
        np.testing.assert_allclose(mat_to_rotvec(_rotvec_to_mat(v)), v, atol=1e-7)
    half_turn = mat_to_rotvec(rot_z(np.pi))
    assert np.linalg.norm(half_turn) == pytest.approx(np.pi) and abs(half_turn[2]) == pytest.approx(np.pi)
    # quaternion (x, y, z, w) of a 30 degree turn about z
    q = np.array([0.0, 0.0, np.sin(np.pi / 12), np.cos(np.pi / 12)])
    np.testing.assert_allclose(quat_to_mat(q), rot_z(np.pi / 6), atol=1e-12)
    assert yaw_of(q) == pytest.approx(np.pi / 6)
    assert wrap(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    assert wrap(0.9 * np.pi / 2, np.pi / 2) == pytest.approx(-0.1 * np.pi / 2)


def test_gripper_starts_pointing_down_with_fingers_along_y():
    env = make_env("lift", seed=0)
    try:
        obs = env.reset(0)
        assert abs(gripper_yaw(obs["robot0_eef_quat_site"])) < 0.1
        z_axis = quat_to_mat(obs["robot0_eef_quat_site"])[:, 2]
        assert z_axis[2] < -0.95
    finally:
        env.close()


@pytest.mark.parametrize("task", sorted(SCRIPTS))
def test_demonstrator_succeeds_on_a_few_episodes(task):
    # the 50-episode numbers are in benchmarks/demonstrators.py; here a handful with a loose bound
    demos, stats = collect_demos(task, 3, seed=11)
    assert stats.attempted == 3 and stats.kept >= 2
    ep = demos.episodes[0]
    assert ep.rewards[-1] == 1.0 and ep.dones[-1] == 1 and ep.rewards[:-1].sum() == 0
    assert ep.actions.shape == (len(ep), 7) and ep.actions.dtype == np.float32
    assert np.all(np.abs(ep.actions) <= 1.0)
    assert ep.states.shape[0] == len(ep)
    assert "object" in ep.obs and "object-state" not in ep.obs
    assert demos.env_args["env_kwargs"]["controller_configs"]["type"] == "BASIC"


def test_noise_is_executed_but_the_clean_action_is_recorded():
    clean, _ = collect_demos("lift", 1, seed=4)
    noisy, _ = collect_demos("lift", 1, seed=4, noise=0.2)
    a, b = clean.episodes[0], noisy.episodes[0]
    # same start, different trajectory
    np.testing.assert_array_equal(a.states[0], b.states[0])
    assert len(a) != len(b) or not np.allclose(a.obs["robot0_eef_pos"], b.obs["robot0_eef_pos"])
    # the recorded actions are exactly what the demonstrator asks for, given what it saw
    policy = make_scripted_policy("lift")
    policy.reset(seed=episode_seed(4, 0))
    for t in range(len(b)):
        frame = {k: v[t].astype(np.float64) for k, v in b.obs.items()}
        np.testing.assert_allclose(policy.act(frame), b.actions[t], atol=1e-4)


def test_jitter_varies_the_plan_deterministically():
    p1 = make_scripted_policy("can", jitter=1.0)
    p1.reset(seed=1)
    j1 = dict(p1.jit)
    p1.reset(seed=2)
    assert not np.allclose(j1["grasp_xy"], p1.jit["grasp_xy"])
    p2 = make_scripted_policy("can", jitter=1.0)
    p2.reset(seed=1)
    np.testing.assert_array_equal(p2.jit["grasp_xy"], j1["grasp_xy"])
    p0 = make_scripted_policy("can")
    assert np.all(p0.jit["grasp_xy"] == 0) and p0.jit["speed"] == 1.0
    with pytest.raises(ValueError):
        make_scripted_policy("can", jitter=2.0)
    with pytest.raises(ValueError, match="no scripted demonstrator"):
        make_scripted_policy("wipe")


def test_policy_interface_returns_a_chunk_and_traces_its_phase():
    policy = make_scripted_policy("stack")
    assert policy.n_obs_steps == 1
    env = make_env("stack", seed=0)
    try:
        obs = env.reset(0)
        history = {k: np.stack([v, v]).astype(np.float32) for k, v in obs.items()}  # (To=2, D)
        chunk = policy(history)
        assert chunk.shape == (1, 7)
        assert policy.trace(history) == {"phase": "approach"}
        policy.reset()
        assert policy.phase == "approach" and policy.steps == 0
    finally:
        env.close()


def _box_quat(yaw):
    return np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])


def test_tall_boxes_are_grasped_across_their_narrow_faces_within_the_wrist_range():
    for task, obj in (("milk", "Milk"), ("cereal", "Cereal")):
        policy = make_scripted_policy(task)
        for yaw in np.linspace(-np.pi, np.pi, 17):
            obs = {f"{obj}_pos": np.array([0.1, -0.25, 0.9]), f"{obj}_quat": _box_quat(yaw)}
            g = policy.grasp_yaw(obs)
            # fingers along the body's y axis (the box's thickness, the carton's ridge) ...
            assert abs(wrap(g - yaw, np.pi)) < 1e-9
            # ... at a yaw that leaves the wrist room to turn with the base on the way to bin 2
            assert -np.pi / 4 - 1e-9 <= g < 3 * np.pi / 4


def test_bread_grasp_keeps_the_hand_off_bin_1s_walls():
    layout = DEFAULT_LAYOUTS["bread"]
    center, half = np.asarray(layout["pick_bin"]), np.asarray(layout["pick_half"])
    assert _hand_clearance(center, 0.0, center, half) > 0.1
    policy = make_scripted_policy("bread")
    # in the middle of bin 1, the faces nearest yaw 0; near a y wall, the hand turns along it
    for y, expected in ((-0.25, 0.0), (-0.40, -np.pi / 2)):
        obs = {"Bread_pos": np.array([0.1, y, 0.84]), "Bread_quat": _box_quat(0.0)}
        assert abs(wrap(policy.grasp_yaw(obs) - expected, np.pi)) < 1e-9


CAP = 45  # env steps: seed 3's first 6 lift attempts take 52, 50, 41, 41, 41, 49 uncapped


def test_two_processes_collect_the_same_demos_in_the_same_order():
    """workers=2 spawns two collectors; every episode depends only on (seed, i), so the demos, their
    names, the failed attempts (the cap cuts some short) and the progress match one process's."""
    kw = {"seed": 3, "noise": 0.05, "jitter": 0.5, "max_steps": CAP}
    p1: list[tuple[int, int, int]] = []
    p2: list[tuple[int, int, int]] = []
    one, s1 = collect_demos("lift", 6, progress=lambda *a: p1.append(a), **kw)
    two, s2 = collect_demos("lift", 6, workers=2, progress=lambda *a: p2.append(a), **kw)
    assert 0 < s1.kept < s1.attempted == 6  # both kinds of attempt
    assert p2 == p1 and p1[-1] == (6, 6, s1.kept)
    assert (s2.attempted, s2.kept, s2.steps) == (s1.attempted, s1.kept, s1.steps)
    assert two.env_args == one.env_args
    assert [e.name for e in two.episodes] == [f"demo_{i}" for i in range(s1.kept)]
    for a, b in zip(one.episodes, two.episodes, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.states, b.states)
        assert a.obs.keys() == b.obs.keys() and all(np.array_equal(a.obs[k], b.obs[k]) for k in a.obs)
        assert a.model_file == b.model_file


def _cube_size(model_xml: str) -> tuple[float, ...]:
    import re

    m = re.search(r'<geom[^>]*name="cube_g0"[^>]*>', model_xml)
    assert m, "no cube geom in the model"
    size = re.search(r'size="([^"]+)"', m.group(0))
    assert size
    return tuple(float(x) for x in size.group(1).split())


def test_object_seeds_spread_the_demos_over_envs_with_other_cube_sizes():
    """One env's demos all show one cube (robosuite sizes it when it builds the env), and an
    evaluation's env, built with its own seed, another. object_seeds=k builds k envs (seeds seed ..
    seed + k - 1): the cube varies across the demos, each group is what its own seed alone gives,
    and the demos are renamed in order."""
    one, _ = collect_demos("lift", 2, seed=5)
    assert _cube_size(one.episodes[0].model_file) == _cube_size(one.episodes[1].model_file)
    steps: list[tuple[int, int, int]] = []
    spread, stats = collect_demos("lift", 3, seed=5, object_seeds=2, progress=lambda *a: steps.append(a))
    sizes = [_cube_size(e.model_file) for e in spread.episodes]
    assert [e.name for e in spread.episodes] == ["demo_0", "demo_1", "demo_2"]
    assert sizes[0] == sizes[1] == _cube_size(one.episodes[0].model_file)  # seed 5's env: 2 episodes
    assert sizes[2] != sizes[0]  # seed 6's env: another cube
    alone, _ = collect_demos("lift", 1, seed=6)
    np.testing.assert_array_equal(spread.episodes[2].actions, alone.episodes[0].actions)
    assert (stats.attempted, stats.kept, steps[-1]) == (3, 3, (3, 3, 3))
    with pytest.raises(ValueError, match="object_seeds"):
        collect_demos("lift", 2, object_seeds=3)
