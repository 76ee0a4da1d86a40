"""Scripted demonstrators for lift, can, milk, bread, cereal, square and stack, acting from privileged
object poses.

Each is a small state machine over phases (approach, descend, grasp, lift, carry, lower, release,
retreat) that servos the end-effector site with OSC_POSE delta actions. After the grasp it servos
the *object* onto its goal (the end-effector moves by the object's error), which absorbs whatever
offset the grasp left. If the object slips out, the script goes back to approaching it.

They are policies in the evaluator's sense (see `sdp.sim.evaluate.Policy`): `policy(obs_history)`
returns an action chunk (1, 7) from the newest frame of the history, `reset()` starts an episode,
`n_obs_steps` is 1 and `trace()` reports the phase. Object poses come from the observation
(`cube_pos`, `Can_pos`, `Milk_pos`/`Milk_quat`, `SquareNut_pos`/`SquareNut_quat`, `cubeA_pos`, ...);
fixed scene constants (the object's bin compartment, the square peg, the table height) come from
`SimEnv.layout()`, with the robosuite 1.5.2 defaults as fallback.

Action facts (robosuite 1.5.2, BASIC controller): position delta ±1 is ±5 cm and rotation (axis-angle)
±1 is ±0.5 rad, both in the base frame; gripper −1 opens and +1 closes. Orientation is controlled from
`robot0_eef_quat_site` (x, y, z, w), whose x axis is the finger-closing axis and z axis the approach.
"""

from __future__ import annotations

import abc
import multiprocessing as mp
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from sdp.data.types import DemoSet, Episode, is_image_key

if TYPE_CHECKING:
    from sdp.sim.cameras import Cameras

POS_SCALE = 0.05  # metres per unit of position action
ROT_SCALE = 0.5  # radians per unit of rotation action
OPEN, CLOSE = -1.0, 1.0
# Under OSC (kp 150) the site moves ~0.27 of the commanded delta per 50 ms step in steady motion
# (measured); servo speeds below are real speeds (m per step), commanded as speed / TRACKING.
TRACKING = 0.27
POS_GAIN = 2.0  # commanded delta per metre of position error, before the speed limit
# The site pointing straight down with yaw 0: site x (fingers) = world +y, site z = world -z.
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

# robosuite 1.5.2 default scene constants, used when no layout is given. The PickPlace objects each
# have their own compartment of bin 2 (`target_bin_placements[object_id]`).
_BIN = {"bin_half": [0.0975, 0.1225], "bin_z": 0.8, "pick_bin": [0.1, -0.25], "pick_half": [0.195, 0.245]}
DEFAULT_LAYOUTS: dict[str, dict[str, Any]] = {
    "lift": {"table_z": 0.8},
    "can": {"bin_target": [0.1975, 0.4025, 0.8], **_BIN},
    "milk": {"bin_target": [0.0025, 0.1575, 0.8], **_BIN},
    "bread": {"bin_target": [0.1975, 0.1575, 0.8], **_BIN},
    "cereal": {"bin_target": [0.0025, 0.4025, 0.8], **_BIN},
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
    # horizontal error of the site allowed while descending onto the object (>= 6 mm); None: descend
    # anyway. The site overshoots the approach point by up to ~3 cm, and a tall object topples if a
    # finger lands on its top: the open fingers clear a 4 cm wide one by 2 cm a side
    descend_tol: float | None = None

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
            if self.descend_tol is not None and np.linalg.norm((pos - eef)[:2]) > self.descend_tol:
                # line up above it first, holding the height (the OSC drifts up if asked to hold the
                # height it has, so never above the approach point)
                z = min(eef[2], pos[2] + self.hover + self.jit["hover"])
                pos = np.array([pos[0], pos[1], z])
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


HAND_HALF = (0.104, 0.032)  # the Panda hand's half extents along the finger axis and across it (m)


def _hand_clearance(xy: np.ndarray, yaw: float, center: np.ndarray, half: np.ndarray) -> float:
    """How far the hand's footprint over `xy` at gripper yaw `yaw` stays inside a box (center, half
    extents) in the xy plane; negative where it reaches over the box's sides."""
    s, c = abs(np.sin(yaw)), abs(np.cos(yaw))  # the fingers close along (-sin yaw, cos yaw)
    ext = np.array([HAND_HALF[0] * s + HAND_HALF[1] * c, HAND_HALF[0] * c + HAND_HALF[1] * s])
    return float(np.min(half - ext - np.abs(xy - center)))


def _box_grasp_yaw(quat: np.ndarray, current: float, period: float = np.pi / 2) -> float:
    """A gripper yaw that closes the fingers on two opposite faces of a box, the one nearest `current`.

    `period` is the symmetry of the box's horizontal section: pi/2 for a square one (a cube: any pair
    of faces), pi for an oblong one, where the fingers must close along the body's y axis (at yaw 0 they
    close along world y).
    """
    return current + wrap(yaw_of(quat) - current, period)


class LiftScript(PickPlaceScript):
    task = "lift"
    carry_z = 0.95

    def obj_pos(self, obs):
        return obs["cube_pos"]

    def grasp(self, obs):
        pos = obs["cube_pos"] + np.r_[self.jit["grasp_xy"], self.jit["grasp_z"]]
        return pos, _box_grasp_yaw(obs["cube_quat"], 0.0)


class StackScript(PickPlaceScript):
    task = "stack"
    carry_z = 0.95

    def obj_pos(self, obs):
        return obs["cubeA_pos"]

    def grasp(self, obs):
        pos = obs["cubeA_pos"] + np.r_[self.jit["grasp_xy"], self.jit["grasp_z"]]
        return pos, _box_grasp_yaw(obs["cubeA_quat"], 0.0)

    def goal(self, obs):
        if "hb" not in self.memory:  # cube B's half-height, from its resting height
            self.memory["hb"] = max(0.015, float(obs["cubeB_pos"][2] - self.layout["table_z"]))
        b = obs["cubeB_pos"]
        # cube A (half-size 2 cm) goes down until it is just above cube B; its yaw does not matter
        return np.array([b[0], b[1], b[2] + self.memory["hb"] + 0.02 + 0.006]), 0.0


class BinScript(PickPlaceScript):
    """Move a PickPlace object (can, milk, bread, cereal) from bin 1 into its compartment of bin 2.

    The four tasks differ only in the object, so subclasses only give its numbers: its observation
    prefix, its shape (where to grasp it, across which faces, how far it hangs below the hand) and where
    in the compartment it goes. Sizes are those of robosuite 1.5.2's meshes (objects/*.xml, scaled),
    relative to the object's origin (`<obj>_pos`). The bins' walls top out at 0.90 and their floors
    are at 0.82; the hand's bottom is 3.1 cm above the site. Success needs the object's origin inside
    its compartment below 0.90, and the site more than 4.2 cm from it.
    """

    obj: str  # robosuite object name, the prefix of its observations (Can: Can_pos, Can_quat)
    grasp_dz: float  # grasp site height above the object's origin
    # symmetry of the object's horizontal section about z (see _box_grasp_yaw); None: round, any yaw
    grasp_period: float | None = None
    yaw_mid = 0.0  # the grasp yaw is taken within half a period of this
    place_inset: tuple[float, float]  # goal from the compartment's corner nearest the robot (-x, -y)
    place_dz: float  # object origin's height above bin_z where lowering stops and it is let go

    def obj_pos(self, obs):
        return obs[f"{self.obj}_pos"]

    def grasp(self, obs):
        pos = self.obj_pos(obs) + np.r_[self.jit["grasp_xy"], self.grasp_dz + self.jit["grasp_z"]]
        return pos, self.grasp_yaw(obs)

    def grasp_yaw(self, obs: Mapping[str, np.ndarray]) -> float:
        """The gripper yaw for grasping the object as it lies now: 0 if round, else across its faces."""
        if self.grasp_period is None:
            return 0.0
        return _box_grasp_yaw(obs[f"{self.obj}_quat"], self.yaw_mid, self.grasp_period)

    def goal(self, obs):
        # the place jitter only moves the goal further in from the corner
        cx, cy, _ = self.layout["bin_target"]
        hx, hy = self.layout.get("bin_half", (0.0975, 0.1225))
        x = cx - hx + self.place_inset[0] + abs(self.jit["place_xy"][0])
        y = cy - hy + self.place_inset[1] + abs(self.jit["place_xy"][1])
        return np.array([x, y, self.layout["bin_z"] + self.place_dz]), 0.0


class CanScript(BinScript):
    """The can (8 cm tall, 5 cm across): grasped 1 cm above its middle, any yaw."""

    task = "can"
    obj = "Can"
    grasp_dz = 0.01
    carry_z = 0.99  # the can hangs ~5 cm below the site
    # the part of the compartment nearest the robot: the far corner is at the edge of the arm's
    # reach, and anywhere in the compartment counts
    place_inset = (0.05, 0.06)
    place_dz = 0.08


class BreadScript(BinScript):
    """The bread: a light (4 g) loaf, grasped across two faces at its widest, like a cube.

    It is 4.8 cm long (body x), 4 cm wide and 4.8 cm tall (-2.3 to +2.5 cm), rounded on top.
    """

    task = "bread"
    obj = "Bread"
    grasp_dz = 0.005
    grasp_period = np.pi / 2
    carry_z = 0.97  # it hangs ~3 cm below the site
    place_inset = (0.06, 0.12)  # the compartment's far side in x is at the edge of the arm's reach
    # let go with the hand above the walls: the compartment (18 x 23 cm inside) leaves the hand
    # (21 x 6 cm) little room; the loaf drops ~3 cm
    place_dz = 0.07

    def grasp_yaw(self, obs):
        # on the loaf, the hand is below the top of bin 1's walls: of the two pairs of faces, take the
        # one nearest yaw 0 unless the hand would then be on a wall and the other keeps it clearer
        first = super().grasp_yaw(obs)
        other = wrap(first + np.pi / 2, np.pi)
        center = np.asarray(self.layout["pick_bin"], dtype=np.float64)
        half = np.asarray(self.layout["pick_half"], dtype=np.float64)
        xy = self.obj_pos(obs)[:2]
        clear = [_hand_clearance(xy, yaw, center, half) for yaw in (first, other)]
        return first if clear[0] >= 0.0 or clear[0] >= clear[1] else other


class TallBoxScript(BinScript):
    """A tall, narrow box (milk, cereal): grasped high across its narrow faces, put in the middle.

    The hand must stay above its top, so it hangs far below the hand, and it topples if a finger
    lands on it.
    """

    grasp_period = np.pi  # the fingers close along the body's y axis
    # The wrist joint turns with the base joint (it is at about 0.8 + base - yaw rad, within +-2.9):
    # carried to bin 2's far compartments at a yaw below about -75 degrees, it reached its limit.
    # [-45, 135) degrees keeps it clear all the way
    yaw_mid = np.pi / 4
    descend_tol = 0.015
    place_inset = (0.09, 0.115)  # the compartment's middle (nothing in it is out of reach)


class MilkScript(TallBoxScript):
    """The milk carton: a 4 x 4 cm box from -6.1 to +5.9 cm, under a gable roof up to +8.3 cm.

    The hand stops on the roof's ridge (along the body's y axis) with the site ~5 cm above the origin,
    so the pads (-0.6 to +1.3 cm about the site) reach only the top of the box. They close along the
    ridge, on the vertical gable ends: across the roof, they would squeeze its slopes and push the
    carton out of the hand.
    """

    task = "milk"
    obj = "Milk"
    grasp_dz = 0.05
    carry_z = 1.04  # the carton hangs ~11 cm below the site
    place_dz = 0.09  # its bottom ~1 cm above the floor


class CerealScript(TallBoxScript):
    """The cereal box: 10 cm wide (body x), 3 cm thick (y), 15 cm tall (-7.5 to +7.5 cm)."""

    task = "cereal"
    obj = "Cereal"
    grasp_dz = 0.05  # the hand's bottom 0.6 cm above the box's top
    carry_z = 1.06  # the box hangs ~12.5 cm below the site
    place_dz = 0.1  # its origin rests at 0.895, and counts as in the bin below 0.90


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
    "milk": MilkScript,
    "bread": BreadScript,
    "cereal": CerealScript,
    "square": SquareScript,
    "stack": StackScript,
}


def make_scripted_policy(
    task: str, layout: Mapping[str, Any] | None = None, *, jitter: float = 0.0, seed: int = 0
) -> ScriptedPolicy:
    """The scripted demonstrator of a short task name (see SCRIPTS)."""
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
    cameras: Cameras | None = None,
    workers: int = 1,
    object_seeds: int = 1,
) -> tuple[DemoSet, CollectStats]:
    """Run the scripted demonstrator for `episodes` attempts and keep the successful ones.

    `object_seeds` > 1 spreads the attempts over that many envs, built with seeds `seed` to
    `seed + object_seeds - 1` (each taking an equal share, its episodes seeded from its own seed).
    robosuite draws some objects' sizes when it builds an env (Lift's cube: 2.0 to 2.2 cm a side, per
    axis), and these envs keep them for every episode (no hard reset). So the demos of one env all
    show one object, and an evaluation, whose env is built with its own seed, shows another: a
    state policy reads the object's pose and does not mind, a camera policy sees a size it never saw.

    Episode i uses the env seed `episode_seed(seed, i)`. `noise` is the std of Gaussian noise added to
    the executed arm actions (the gripper is left clean); the *clean* action is recorded, so the data
    shows how to recover from perturbations (as in DART). `jitter` in [0, 1] varies the waypoints per
    episode. Each kept demo ends at its first successful step. `progress(done, total, kept)`.

    With `cameras` (sdp.sim.cameras.Cameras), each step's frames are recorded into `Episode.images`
    as the demonstrator acts (it acts on the state, not on them, so the demos are the same with or
    without). Each episode keeps its states and the model XML they belong to (`model_file`), so that
    frames can be rendered later from the states (sdp.sim.render_states).

    `workers` > 1 rolls the episodes out in that many spawned processes, each with its own env. An
    episode depends only on (seed, i), so the demos are the same as with one process, in the same
    order.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not 1 <= object_seeds <= episodes:
        raise ValueError(f"object_seeds must be between 1 and episodes ({episodes}), got {object_seeds}")
    if object_seeds > 1:
        return _collect_over_envs(
            task, episodes, seed, noise, jitter, max_steps, progress, cameras, workers, object_seeds
        )
    t0 = time.perf_counter()
    stats = CollectStats()
    kept: list[Episode] = []
    env_args: dict[str, Any] = {}
    attempts = _attempts(task, episodes, seed, noise, jitter, max_steps, cameras, workers)
    for i, (episode, args) in enumerate(attempts):
        env_args = args  # the same in every process
        stats.attempted += 1
        if episode is not None:
            episode.name = f"demo_{len(kept)}"
            kept.append(episode)
            stats.kept += 1
            stats.steps.append(len(episode.actions))
        if progress:
            progress(i + 1, episodes, stats.kept)
    stats.wall_time = time.perf_counter() - t0
    return DemoSet(episodes=kept, env_args=env_args), stats


def _collect_over_envs(
    task: str,
    episodes: int,
    seed: int,
    noise: float,
    jitter: float,
    max_steps: int | None,
    progress: Callable[[int, int, int], None] | None,
    cameras: Cameras | None,
    workers: int,
    object_seeds: int,
) -> tuple[DemoSet, CollectStats]:
    """collect_demos over `object_seeds` envs (see there), merged in env order."""
    t0 = time.perf_counter()
    stats = CollectStats()
    kept: list[Episode] = []
    env_args: dict[str, Any] = {}
    for k in range(object_seeds):
        share = episodes // object_seeds + (k < episodes % object_seeds)
        done = stats.attempted

        def step(i: int, _total: int, _kept: int, done: int = done) -> None:
            if progress:
                progress(done + i, episodes, stats.kept + _kept)

        demos, sub = collect_demos(
            task,
            share,
            seed=seed + k,
            noise=noise,
            jitter=jitter,
            max_steps=max_steps,
            progress=step,
            cameras=cameras,
            workers=workers,
        )
        env_args = env_args or demos.env_args
        kept += demos.episodes
        stats.attempted += sub.attempted
        stats.kept += sub.kept
        stats.steps += sub.steps
    for i, episode in enumerate(kept):
        episode.name = f"demo_{i}"
    stats.wall_time = time.perf_counter() - t0
    return DemoSet(episodes=kept, env_args=env_args), stats


_Attempt = tuple["Episode | None", dict[str, Any]]  # (the demo, or None if it failed; the env's args)


def _attempts(
    task: str,
    episodes: int,
    seed: int,
    noise: float,
    jitter: float,
    max_steps: int | None,
    cameras: Cameras | None,
    workers: int,
) -> Iterator[_Attempt]:
    """Each episode's attempt, in episode order: here, or in `workers` spawned processes."""
    job = (task, seed, noise, jitter, max_steps, cameras)
    workers = min(workers, episodes)
    if workers == 1:
        _init_collector(*job)
        try:
            yield from map(_attempt, range(episodes))
        finally:
            _close_collector()
        return
    ctx = mp.get_context("spawn")  # a fresh interpreter: no sim or GL context inherited by fork
    with ctx.Pool(workers, initializer=_init_collector, initargs=job) as pool:
        yield from pool.imap(_attempt, range(episodes))


_COLLECTOR: dict[str, Any] = {}  # this process's env, demonstrator and settings (_init_collector)


def _init_collector(
    task: str, seed: int, noise: float, jitter: float, max_steps: int | None, cameras: Cameras | None
) -> None:
    from sdp.sim.envs import make_env

    env = make_env(task, seed, cameras=cameras)
    _COLLECTOR.update(
        env=env,
        policy=make_scripted_policy(task, env.layout(), jitter=jitter),
        seed=seed,
        noise=noise,
        cap=int(max_steps or env.max_steps),
        cameras=cameras,
    )


def _close_collector() -> None:
    env = _COLLECTOR.pop("env", None)
    if env is not None:
        env.close()


def _attempt(i: int) -> _Attempt:
    """Episode i with this process's env: the demo up to its first successful step, or None."""
    from sdp.seeding import episode_seed

    env, policy, noise, cameras = (_COLLECTOR[k] for k in ("env", "policy", "noise", "cameras"))
    ep_seed = episode_seed(_COLLECTOR["seed"], i)
    rng = np.random.default_rng(ep_seed)
    obs = env.reset(ep_seed)
    policy.reset(seed=ep_seed)
    frames: list[dict[str, np.ndarray]] = []
    actions: list[np.ndarray] = []
    states: list[np.ndarray] = []
    success = False
    while len(actions) < _COLLECTOR["cap"] and not success:
        frames.append(obs)
        states.append(env.get_state())
        action = policy.act(obs)
        executed = action.copy()
        if noise > 0:
            executed[:6] = np.clip(executed[:6] + rng.normal(0.0, noise, size=6), -1.0, 1.0)
        obs, _, success = env.step(executed)
        actions.append(action)
    if not success:
        return None, env.env_args
    t = len(actions)
    keys = [k for k in frames[0] if k != "object-state" and not is_image_key(k)]
    rewards = np.zeros(t)
    rewards[-1] = 1.0
    episode = Episode(
        obs={k: np.stack([f[k] for f in frames]).astype(np.float32).reshape(t, -1) for k in keys},
        images={k: np.stack([f[k] for f in frames]) for k in (cameras.keys if cameras else ())},
        model_file=env.model_xml(),
        actions=np.stack(actions).astype(np.float32),
        rewards=rewards,
        dones=rewards.astype(np.int64),
        states=np.stack(states),
        name=f"attempt_{i}",
    )
    return episode, env.env_args
