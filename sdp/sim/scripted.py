"""Scripted demonstrators for lift, can, square and stack, acting from privileged object poses.

Each is a small state machine over phases (approach, descend, grasp, lift, carry, lower, release,
retreat) that servos the end-effector site with OSC_POSE delta actions. After the grasp it servos
the *object* onto its goal (the end-effector moves by the object's error), which absorbs whatever
offset the grasp left. If the object slips out, the script goes back to approaching it.

They are policies in the evaluator's sense (see `sdp.sim.evaluate.Policy`): `policy(obs_history)`
returns an action chunk (1, 7) from the newest frame of the history, `reset()` starts an episode,
`n_obs_steps` is 1 and `trace()` reports the phase. Object poses come from the observation
(`cube_pos`, `Can_pos`, `SquareNut_pos`/`SquareNut_quat`, `cubeA_pos`, ...); fixed scene constants
(the can's bin, the square peg, the table height) come from `SimEnv.layout()`, with the robosuite
1.5.2 defaults as fallback.

Action facts (robosuite 1.5.2, BASIC controller): position delta ±1 is ±5 cm and rotation (axis-angle)
±1 is ±0.5 rad, both in the base frame; gripper −1 opens and +1 closes. Orientation is controlled from
`robot0_eef_quat_site` (x, y, z, w), whose x axis is the finger-closing axis and z axis the approach.
"""

from __future__ import annotations

import abc
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sdp.data.types import DemoSet, Episode

POS_SCALE = 0.05  # metres per unit of position action
ROT_SCALE = 0.5  # radians per unit of rotation action
OPEN, CLOSE = -1.0, 1.0
# Under OSC (kp 150) the site moves ~0.27 of the commanded delta per 50 ms step in steady motion
# (measured); servo speeds below are real speeds (m per step), commanded as speed / TRACKING.
TRACKING = 0.27
POS_GAIN = 2.0  # commanded delta per metre of position error, before the speed limit
# The site pointing straight down with yaw 0: site x (fingers) = world +y, site z = world -z.
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

# robosuite 1.5.2 default scene constants, used when no layout is given.
DEFAULT_LAYOUTS: dict[str, dict[str, Any]] = {
    "lift": {"table_z": 0.8},
    "can": {"bin_target": [0.1975, 0.4025, 0.8], "bin_half": [0.0975, 0.1225], "bin_z": 0.8},
    "square": {"table_z": 0.82, "peg_pos": [0.23, 0.1, 0.85]},
    "stack": {"table_z": 0.8},
}


# -- rotation helpers (quaternions are x, y, z, w) --------------------------------------------------


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def mat_to_rotvec(m: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a rotation matrix, angle in [0, pi]."""
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]) / 2.0  # sin(angle) * axis
    s = np.linalg.norm(v)
    c = (np.trace(m) - 1.0) / 2.0  # cos(angle)
    if s > 1e-6:
        return np.arctan2(s, c) * v / s
    if c > 0:
        return np.zeros(3)
    # angle ~ pi: the axis is the column of (m + I) / 2 with the largest norm
    b = (m + np.eye(3)) / 2.0
    axis = b[:, int(np.argmax(np.diag(b)))]
    return np.pi * axis / np.linalg.norm(axis)


def yaw_of(q: np.ndarray) -> float:
    """Heading of a body's x axis in the world xy plane."""
    m = quat_to_mat(q)
    return float(np.arctan2(m[1, 0], m[0, 0]))


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def gripper_yaw(site_quat: np.ndarray) -> float:
    """Yaw of the gripper relative to R_DOWN (0 when the fingers close along world y)."""
    fx, fy = quat_to_mat(site_quat)[:2, 0]
    return float(np.arctan2(-fx, fy))


def wrap(a: float, period: float = 2 * np.pi) -> float:
    """Wrap an angle into [-period/2, period/2)."""
    return float((a + period / 2) % period - period / 2)


# -- the state machine ------------------------------------------------------------------------------


class ScriptedPolicy(abc.ABC):
    """Base class: phase bookkeeping, servoing, jitter. Subclasses define `plan(obs) -> action`."""

    task = ""
    n_obs_steps = 1  # the script only needs the newest frame

    def __init__(self, layout: Mapping[str, Any] | None = None, *, jitter: float = 0.0, seed: int = 0):
        if not 0.0 <= jitter <= 1.0:
            raise ValueError(f"jitter must be in [0, 1], got {jitter}")
        self.layout = {**DEFAULT_LAYOUTS.get(self.task, {}), **dict(layout or {})}
        self.jitter = float(jitter)  # 0: one fixed plan; 1: waypoints vary by up to ~1-2 cm, speed 20%
        self._rng = np.random.default_rng(seed)
        self.reset()

    # -- the evaluator's interface ---------------------------------------------------------------

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: first phase, fresh waypoint jitter (reseeded if `seed` is given)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.phase = "approach"
        self.phase_steps = 0
        self.steps = 0
        self.memory: dict[str, Any] = {}
        self.speed = 0.0  # how far the site moved during the last step (m)
        self._prev_eef: np.ndarray | None = None
        u = self._rng.uniform(-1.0, 1.0, size=8) * self.jitter
        self.jit = {
            "grasp_xy": u[0:2] * 0.004,  # grasp point offset (m)
            "grasp_z": u[2] * 0.004,
            "hover": u[3] * 0.02,  # approach height offset
            "carry": u[4] * 0.015,  # carry height offset
            "place_xy": u[5:7] * 0.01,  # placement offset (only where the goal region allows it)
            "speed": 1.0 + 0.2 * u[7],
        }

    def __call__(self, obs_history: Mapping[str, np.ndarray]) -> np.ndarray:
        """(To, D) history per key -> action chunk (1, 7) for the newest frame."""
        obs = {k: np.asarray(v)[-1] for k, v in obs_history.items()}
        return self.act(obs)[None, :]

    def trace(self, obs_history: Mapping[str, np.ndarray]) -> dict[str, Any]:
        return {"phase": self.phase}

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """One observation frame -> one clean action (7,)."""
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        self.speed = 0.0 if self._prev_eef is None else float(np.linalg.norm(eef - self._prev_eef))
        self._prev_eef = eef.copy()
        action = self.plan(obs)
        self.steps += 1
        self.phase_steps += 1
        return np.clip(action, -1.0, 1.0)

    @abc.abstractmethod
    def plan(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action (7,) for the newest observation, advancing the phase machine."""

    # -- helpers for subclasses ------------------------------------------------------------------

    def goto(self, phase: str) -> None:
        self.phase = phase
        self.phase_steps = 0

    def servo(
        self, obs: Mapping[str, np.ndarray], pos: np.ndarray, yaw: float, grip: float, speed: float = 0.01
    ) -> np.ndarray:
        """Action moving the site toward `pos` (about `speed` m/step at most), at yaw `yaw`, pointing down."""
        err = POS_GAIN * (np.asarray(pos, dtype=np.float64) - obs["robot0_eef_pos"])
        step = speed * self.jit["speed"] / TRACKING
        n = np.linalg.norm(err)
        if n > step:
            err = err * (step / n)
        rot = mat_to_rotvec(rot_z(yaw) @ R_DOWN @ quat_to_mat(obs["robot0_eef_quat_site"]).T)
        a = np.linalg.norm(rot)
        if a > 0.15:
            rot = rot * (0.15 / a)
        return np.concatenate([err / POS_SCALE, rot / ROT_SCALE, [grip]])

    @staticmethod
    def near(obs: Mapping[str, np.ndarray], pos: np.ndarray, tol: float, tol_z: float | None = None) -> bool:
        err = np.asarray(pos) - obs["robot0_eef_pos"]
        return bool(np.linalg.norm(err[:2]) < tol and abs(err[2]) < (tol if tol_z is None else tol_z))

    @staticmethod
    def yaw_ok(obs: Mapping[str, np.ndarray], yaw: float, tol: float = 0.08) -> bool:
        return abs(wrap(gripper_yaw(obs["robot0_eef_quat_site"]) - yaw)) < tol

    @staticmethod
    def closed(obs: Mapping[str, np.ndarray]) -> bool:
        """True once the fingers have stopped closing (on an object or fully)."""
        q = obs["robot0_gripper_qpos"]
        return bool(abs(q[0] - q[1]) < 0.079)


class PickPlaceScript(ScriptedPolicy):
    """Pick an object with a top grasp and put it down at a goal (or just hold it up: lift).

    Subclasses say where the object is (`obj_pos`), where and at which yaw to grasp it (`grasp`),
    where the object goes (`goal`, or None to stop after lifting), and the heights to use.
    """

    hover = 0.08  # approach height above the grasp point
    carry_z = 1.0  # site height while carrying
    release_steps = 8
    grasp_steps = 10
    retreat = 0.12  # how far up to move after releasing
    place_tol = 0.006  # horizontal error of the object allowed before lowering it

    @abc.abstractmethod
    def obj_pos(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The object's position (3,)."""

    @abc.abstractmethod
    def grasp(self, obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, float]:
        """(site position (3,), gripper yaw) for grasping the object where it is now."""

    def goal(self, obs: Mapping[str, np.ndarray]) -> tuple[np.ndarray, float] | None:
        """(object position (3,) to put it down at, gripper yaw change still to make), or None.

        The yaw change is relative to the gripper's current yaw (0: keep the grasp's yaw).
        """
        return None

    def plan(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        eef = obs["robot0_eef_pos"]
        cur_yaw = gripper_yaw(obs["robot0_eef_quat_site"])
        if self.phase == "approach":
            pos, yaw = self.grasp(obs)
            above = pos + np.array([0.0, 0.0, self.hover + self.jit["hover"]])
            if eef[2] < above[2] - 0.03 and np.linalg.norm((pos - eef)[:2]) > 0.02:
                above = np.array([eef[0], eef[1], above[2]])  # rise first, clear of the object
            if self.near(obs, above, 0.01, 0.02) and self.yaw_ok(obs, yaw):
                self.goto("descend")
            return self.servo(obs, above, yaw, OPEN, 0.015)
        if self.phase == "descend":
            pos, yaw = self.grasp(obs)
            if self.near(obs, pos, 0.006, 0.006) or self.phase_steps > 40:
                self.goto("grasp")
            return self.servo(obs, pos, yaw, OPEN, 0.006)
        if self.phase == "grasp":
            if "hold" not in self.memory:
                self.memory["hold"] = (eef.copy(), cur_yaw)
            pos, yaw = self.memory["hold"]
            if self.phase_steps >= self.grasp_steps and self.closed(obs):
                self.memory.pop("hold")
                self.memory["grasp_yaw"] = cur_yaw
                self.memory["grasp_offset"] = eef - self.obj_pos(obs)
                self.goto("lift")
            return self.servo(obs, pos, yaw, CLOSE, 0.005)
        if self.dropped(obs):
            self.memory.clear()
            self.goto("approach")
            return self.servo(obs, eef + np.array([0, 0, 0.02]), cur_yaw, OPEN)
        goal = self.goal(obs)
        carry = self.carry_z + self.jit["carry"]
        if self.phase == "lift":
            yaw = self.memory["grasp_yaw"]
            target = np.array([eef[0], eef[1], carry])
            if goal is None:  # lift only: go up and stay
                return self.servo(obs, target, yaw, CLOSE, 0.01)
            if eef[2] > carry - 0.03:
                self.goto("carry")
            return self.servo(obs, target, yaw, CLOSE, 0.012)
        assert goal is not None
        if self.phase in ("release", "retreat"):
            return self._let_go(obs)
        obj_goal, turn = goal
        yaw = cur_yaw + turn if turn else self.memory["grasp_yaw"]
        # servo the object: the site moves by the object's error
        obj = self.obj_pos(obs)
        if self.phase == "carry":
            err = obj_goal - obj
            target = np.array([eef[0] + err[0], eef[1] + err[1], carry])
            settled = self.speed < 0.002 and self.yaw_ok(obs, yaw, 0.05)
            if np.linalg.norm(err[:2]) < self.place_tol and settled:
                self.goto("lower")
            return self.servo(obs, target, yaw, CLOSE, 0.012)
        if self.phase == "lower":
            err = obj_goal - obj
            # fix the horizontal error first: descend only while it is within tolerance
            dz = err[2] if np.linalg.norm(err[:2]) < self.place_tol else 0.0
            target = eef + np.array([err[0], err[1], dz])
            if err[2] > -0.004 or self.phase_steps > 60:
                self.goto("release")
            return self.servo(obs, target, yaw, CLOSE, 0.005)
        raise AssertionError(f"unknown phase {self.phase!r}")

    def _let_go(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Open the hand where it is, then move straight up by `retreat`."""
        if "hold" not in self.memory:
            self.memory["hold"] = (obs["robot0_eef_pos"].copy(), gripper_yaw(obs["robot0_eef_quat_site"]))
        if self.phase == "release":
            if self.phase_steps >= self.release_steps:
                self.goto("retreat")
            pos, yaw = self.memory["hold"]
            return self.servo(obs, pos, yaw, OPEN, 0.005)
        # retreat straight up, then stay
        pos, yaw = self.memory["hold"]
        return self.servo(obs, pos + np.array([0.0, 0.0, self.retreat]), yaw, OPEN, 0.012)

    def dropped(self, obs: Mapping[str, np.ndarray]) -> bool:
        """The object is no longer in the hand (before the release phase)."""
        if self.phase not in ("lift", "carry", "lower") or "grasp_offset" not in self.memory:
            return False
        # compare distances, not vectors: turning the object about the fingers turns the offset
        offset = obs["robot0_eef_pos"] - self.obj_pos(obs)
        start = self.memory["grasp_offset"]
        moved = abs(np.linalg.norm(offset) - np.linalg.norm(start))
        return bool(moved > 0.02 or abs(offset[2] - start[2]) > 0.02)


def _cube_grasp_yaw(quat: np.ndarray, current: float) -> float:
    """A gripper yaw that closes the fingers on two opposite faces of a cube (90-degree symmetry)."""
    return current + wrap(yaw_of(quat) - current, np.pi / 2)


class LiftScript(PickPlaceScript):
    task = "lift"
    carry_z = 0.95

    def obj_pos(self, obs):
        return obs["cube_pos"]

    def grasp(self, obs):
        pos = obs["cube_pos"] + np.r_[self.jit["grasp_xy"], self.jit["grasp_z"]]
        return pos, _cube_grasp_yaw(obs["cube_quat"], 0.0)


class StackScript(PickPlaceScript):
    task = "stack"
    carry_z = 0.95

    def obj_pos(self, obs):
        return obs["cubeA_pos"]

    def grasp(self, obs):
        pos = obs["cubeA_pos"] + np.r_[self.jit["grasp_xy"], self.jit["grasp_z"]]
        return pos, _cube_grasp_yaw(obs["cubeA_quat"], 0.0)

    def goal(self, obs):
        if "hb" not in self.memory:  # cube B's half-height, from its resting height
            self.memory["hb"] = max(0.015, float(obs["cubeB_pos"][2] - self.layout["table_z"]))
        b = obs["cubeB_pos"]
        # cube A (half-size 2 cm) goes down until it is just above cube B; its yaw does not matter
        return np.array([b[0], b[1], b[2] + self.memory["hb"] + 0.02 + 0.006]), 0.0


class CanScript(PickPlaceScript):
    task = "can"
    carry_z = 0.99  # bin walls top out at 0.90; the can hangs ~5 cm below the site

    def obj_pos(self, obs):
        return obs["Can_pos"]

    def grasp(self, obs):
        pos = obs["Can_pos"] + np.r_[self.jit["grasp_xy"], 0.01 + self.jit["grasp_z"]]
        return pos, 0.0

    def goal(self, obs):
        # aim at the part of the can's compartment nearest the robot: the far corner is at the edge
        # of the arm's reach, and anywhere in the compartment counts
        cx, cy, _ = self.layout["bin_target"]
        hx, hy = self.layout.get("bin_half", (0.0975, 0.1225))
        x = cx - hx + 0.05 + abs(self.jit["place_xy"][0])
        y = cy - hy + 0.06 + abs(self.jit["place_xy"][1])
        return np.array([x, y, self.layout["bin_z"] + 0.08]), 0.0


class SquareScript(PickPlaceScript):
    task = "square"
    carry_z = 1.0  # the peg's top is at 0.95
    handle = 0.054  # the handle is this far along the nut's +x axis from SquareNut_pos
    place_tol = 0.003  # the hole clears the peg by 5 mm a side

    def obj_pos(self, obs):
        return obs["SquareNut_pos"]

    def grasp(self, obs):
        nut = yaw_of(obs["SquareNut_quat"])
        # the nut will be turned to a multiple of 90 degrees so its square hole fits the peg; never
        # to 0, which points the handle away from the robot, at the edge of its reach
        target = min((np.pi / 2, np.pi, -np.pi / 2), key=lambda a: abs(wrap(a - nut)))
        turn = wrap(target - nut)
        # fingers close across the handle: gripper yaw = nut yaw (mod 180 degrees); take the one
        # that keeps the wrist nearest its middle during the turn
        yaw = min((wrap(nut), wrap(nut + np.pi)), key=lambda g: max(abs(g), abs(g + turn)))
        self.memory["nut_target"] = target
        off = rot_z(nut) @ np.array([self.handle, 0.0, 0.0])
        pos = obs["SquareNut_pos"] + off + np.r_[0.0, 0.0, 0.004 + self.jit["grasp_z"]]
        return pos, yaw

    def goal(self, obs):
        peg = np.asarray(self.layout["peg_pos"], dtype=np.float64)
        # turn the gripper by the nut's remaining yaw error (closed loop on the nut, not the hand)
        turn = wrap(self.memory["nut_target"] - yaw_of(obs["SquareNut_quat"]))
        return np.array([peg[0], peg[1], self.layout["table_z"] + 0.035]), turn


SCRIPTS: dict[str, type[PickPlaceScript]] = {
    "lift": LiftScript,
    "can": CanScript,
    "square": SquareScript,
    "stack": StackScript,
}


def make_scripted_policy(
    task: str, layout: Mapping[str, Any] | None = None, *, jitter: float = 0.0, seed: int = 0
) -> ScriptedPolicy:
    """The scripted demonstrator of a short task name (lift, can, square, stack)."""
    if task not in SCRIPTS:
        raise ValueError(f"no scripted demonstrator for task {task!r}: expected one of {sorted(SCRIPTS)}")
    return SCRIPTS[task](layout, jitter=jitter, seed=seed)


# -- demonstration collection ------------------------------------------------------------------------


@dataclass
class CollectStats:
    attempted: int = 0
    kept: int = 0
    steps: list[int] = field(default_factory=list)  # lengths of the kept demos
    wall_time: float = 0.0  # seconds

    @property
    def success_rate(self) -> float:
        return self.kept / self.attempted if self.attempted else 0.0

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.steps)) if self.steps else 0.0


def collect_demos(
    task: str,
    episodes: int,
    *,
    seed: int = 0,
    noise: float = 0.0,
    jitter: float = 0.0,
    max_steps: int | None = None,
    progress: Callable[[int, int, int], None] | None = None,
) -> tuple[DemoSet, CollectStats]:
    """Run the scripted demonstrator for `episodes` attempts and keep the successful ones.

    Episode i uses the env seed `episode_seed(seed, i)`. `noise` is the std of Gaussian noise added to
    the executed arm actions (the gripper is left clean); the *clean* action is recorded, so the data
    shows how to recover from perturbations (as in DART). `jitter` in [0, 1] varies the waypoints per
    episode. Each kept demo ends at its first successful step. `progress(done, total, kept)`.
    """
    from sdp.seeding import episode_seed
    from sdp.sim.envs import make_env

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    t0 = time.perf_counter()
    env = make_env(task, seed)
    policy = make_scripted_policy(task, env.layout(), jitter=jitter)
    cap = int(max_steps or env.max_steps)
    stats = CollectStats()
    kept: list[Episode] = []
    for i in range(episodes):
        ep_seed = episode_seed(seed, i)
        rng = np.random.default_rng(ep_seed)
        obs = env.reset(ep_seed)
        policy.reset(seed=ep_seed)
        frames, actions, states, success = [], [], [], False
        while len(actions) < cap and not success:
            frames.append(obs)
            states.append(env.get_state())
            action = policy.act(obs)
            executed = action.copy()
            if noise > 0:
                executed[:6] = np.clip(executed[:6] + rng.normal(0.0, noise, size=6), -1.0, 1.0)
            obs, _, success = env.step(executed)
            actions.append(action)
        stats.attempted += 1
        if success:
            t = len(actions)
            keys = [k for k in frames[0] if k != "object-state"]
            rewards = np.zeros(t)
            rewards[-1] = 1.0
            kept.append(
                Episode(
                    obs={k: np.stack([f[k] for f in frames]).astype(np.float32).reshape(t, -1) for k in keys},
                    actions=np.stack(actions).astype(np.float32),
                    rewards=rewards,
                    dones=rewards.astype(np.int64),
                    states=np.stack(states),
                    name=f"demo_{len(kept)}",
                )
            )
            stats.kept += 1
            stats.steps.append(t)
        if progress:
            progress(i + 1, episodes, stats.kept)
    env.close()
    stats.wall_time = time.perf_counter() - t0
    return DemoSet(episodes=kept, env_args=env.env_args), stats
