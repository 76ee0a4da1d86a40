"""robosuite environments behind short task names, built headless and seeded per episode.

`make_env("lift", seed)` returns a `SimEnv`: a thin wrapper whose observations are a pure function of
the simulator state. That matters for three reasons:

- robosuite's own `step()` returns observations sampled at the *first* substep of the control period
  (and relative-pose sensors read last period's cache), so they lag the state by up to 50 ms.
  `SimEnv` calls `sim.forward()` and refreshes the observables twice, so that the observation of
  state s is the same whether s was reached by stepping, or set from a recorded state
  (`set_state`, used to convert raw demonstration files). Training data, evaluation and replay then
  agree bit for bit.
- Episode i's initial placement is a deterministic function of (seed, i), however episodes are split
  over processes: every process builds its env with the same construction seed (the model, e.g. the
  Lift cube's size, is sampled once at construction because `hard_reset=False`), and `reset(s)`
  reseeds the env's generator *in place* before resetting. The placement samplers hold a reference
  to that generator, so reassigning `env.rng` would not work. A reset costs ~5 ms, a fresh env ~0.5 s.
- `object-state` is also exposed as `object` (robomimic's name).
- With `cameras` (sdp.sim.cameras.Cameras), each observation also holds `<camera>_image` frames,
  (H, W, 3) uint8 upright, rendered once per observed state; without, nothing is rendered.

Observation quaternions are (x, y, z, w), as robosuite gives them.
"""

from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sdp.data.types import canonical_obs_key
from sdp.sim.cameras import CameraRenderer, Cameras

ROBOT = "Panda"
ENV_VERSION = "1.5.2"  # the robosuite version these tasks were built and tuned with
UNREPRODUCIBLE_OBS = frozenset({"robot0_joint_acc"})  # not a function of the sim state (see observe)


@dataclass(frozen=True)
class SimTask:
    """A short task name and the robosuite environment behind it (the model's view of a task, its
    observation keys and action dim, is sdp.config.TaskSpec)."""

    name: str  # short name, e.g. "can"
    env_name: str  # robosuite environment class, e.g. "PickPlaceCan"
    max_steps: int  # default episode cap at 20 Hz (see TASKS)
    description: str = ""

    def __post_init__(self) -> None:
        if self.max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")


# Default caps at 20 Hz. The scripted demonstrators finish in roughly half of these (see
# benchmarks/results/demonstrators.json); a learned policy gets the slack that robomimic's
# evaluation horizons also give.
TASKS: dict[str, SimTask] = {
    "lift": SimTask("lift", "Lift", 200, "lift the red cube off the table"),
    "can": SimTask("can", "PickPlaceCan", 400, "move the can into its bin compartment"),
    "milk": SimTask("milk", "PickPlaceMilk", 400, "move the milk carton into its bin compartment"),
    "bread": SimTask("bread", "PickPlaceBread", 400, "move the bread into its bin compartment"),
    "cereal": SimTask("cereal", "PickPlaceCereal", 400, "move the cereal box into its bin compartment"),
    "square": SimTask("square", "NutAssemblySquare", 500, "put the square nut onto its peg"),
    "stack": SimTask("stack", "Stack", 400, "stack the red cube on the green cube"),
}


OTHER_ENV_MAX_STEPS = 500  # cap for robosuite envs that have no short name here


def sim_task(task: str) -> SimTask:
    """The SimTask of a short task name, or of a robosuite env name (e.g. "PickPlaceCan", "Door").

    Single-arm robosuite envs without a short name get a SimTask named after the env, with a
    step cap of OTHER_ENV_MAX_STEPS; they have no scripted demonstrator.
    """
    if task in TASKS:
        return TASKS[task]
    for spec in TASKS.values():
        if spec.env_name == task:
            return spec
    if task[:1].isupper():  # only then is it worth importing robosuite to look it up
        from robosuite.environments.base import REGISTERED_ENVS

        if task in REGISTERED_ENVS and not task.startswith("TwoArm"):
            return SimTask(task, task, OTHER_ENV_MAX_STEPS, f"robosuite {task}")
    raise ValueError(f"unknown task {task!r}: expected one of {sorted(TASKS)} or a robosuite env name")


def simulator_for(env: str | None, task: str) -> str | None:
    """What evaluating a task rolls out in: its env (TaskSpec.env), else its own name when that is a
    short task name or the env of one here; None when it has no simulator (a dataset recorded on a
    real robot, with empty env_args). Cheap: it never imports robosuite."""
    if env:
        return env
    if task in TASKS or any(t.env_name == task for t in TASKS.values()):
        return task
    return None


def controller_config() -> dict[str, Any]:
    """robosuite's BASIC composite controller for the Panda: OSC_POSE arm (delta, base frame) + gripper.

    Only the `right` part is kept: the Panda has no other parts, and robosuite warns about each one.
    """
    import robosuite

    cfg = robosuite.load_composite_controller_config(controller="BASIC", robot=ROBOT)
    cfg["body_parts"] = {"right": cfg["body_parts"]["right"]}
    return cfg


def default_env_kwargs(seed: int = 0) -> dict[str, Any]:
    """The keyword arguments of `robosuite.make` (besides env_name): headless, low-dim, 20 Hz."""
    return {
        "robots": ROBOT,
        "controller_configs": controller_config(),
        "has_renderer": False,
        "has_offscreen_renderer": False,
        "use_camera_obs": False,
        "use_object_obs": True,
        "control_freq": 20,
        "hard_reset": False,  # ~100x faster resets; placements are still resampled
        "reward_shaping": False,
        "ignore_done": True,  # episode caps are ours (SimTask.max_steps)
        "seed": int(seed),  # construction seed: fixes the model (e.g. the Lift cube's size)
    }


def env_args(task: str, seed: int = 0) -> dict[str, Any]:
    """robomimic-style `env_args` (JSON-able) that `make_env_from_args` turns back into the env."""
    spec = sim_task(task)
    return {
        "env_name": spec.env_name,
        "env_version": ENV_VERSION,
        "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
        "env_kwargs": default_env_kwargs(seed),
    }


def make_env(task: str, seed: int = 0, cameras: Cameras | None = None, **overrides: Any) -> SimEnv:
    """Build the env of a short task name (see TASKS) or robosuite env name. `overrides` go to
    robosuite.make; `cameras` adds their frames to the observations."""
    args = env_args(task, seed)
    args["env_kwargs"].update(overrides)
    return make_env_from_args(args, cameras=cameras)


def make_env_from_args(
    env_args: dict[str, Any], seed: int | None = None, cameras: Cameras | None = None
) -> SimEnv:
    """Rebuild an env from robomimic-style env_args; `seed` overrides the recorded construction seed.

    robosuite is built headless and low-dim whatever the file says. Frames come from `cameras` only
    (sdp.sim.cameras renders them, once per state, not robosuite's camera observables); pass
    `Cameras.from_env_args(env_args)` to render what a file recorded. The returned env's env_args
    record `cameras` as robomimic does.
    """
    import robosuite

    _quiet_robosuite()
    if "env_name" not in env_args:
        raise ValueError("env_args has no env_name")
    kwargs = copy.deepcopy(dict(env_args.get("env_kwargs", {})))
    kwargs.update(has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False)
    kwargs.setdefault("robots", ROBOT)
    kwargs.setdefault("use_object_obs", True)
    kwargs.setdefault("control_freq", 20)
    kwargs.setdefault("hard_reset", False)
    kwargs.setdefault("ignore_done", True)
    kwargs.setdefault("controller_configs", controller_config())
    for key in ("camera_names", "camera_heights", "camera_widths", "camera_depths", "render_camera"):
        kwargs.pop(key, None)
    if seed is not None:
        kwargs["seed"] = int(seed)
    kwargs.setdefault("seed", 0)
    env = robosuite.make(env_args["env_name"], **kwargs)
    # robosuite hides its visualization sites (the gripper's target marker, ...) in reset(), not at
    # construction: hide them now, so that a state rendered before the first reset (a replay) looks
    # as it did live. Only site colours change; the physics does not see them.
    env.visualize(vis_settings={vis: False for vis in env._visualizations})
    out_args = {
        "env_name": env_args["env_name"],
        "env_version": env_args.get("env_version", ENV_VERSION),
        "type": 1,
        "env_kwargs": kwargs,
    }
    if cameras is not None:
        out_args = cameras.record(out_args)
    return SimEnv(env, out_args, cameras)


def _quiet_robosuite() -> None:
    # robosuite logs an INFO line per controller load; keep warnings and errors.
    logging.getLogger("robosuite_logs").setLevel(logging.WARNING)


class SimEnv:
    """A robosuite env whose observations are a pure function of the simulator state."""

    def __init__(self, env: Any, env_args: dict[str, Any], cameras: Cameras | None = None):
        self.env = env  # the robosuite env
        self.env_args = env_args  # JSON-able; make_env_from_args(env_args) rebuilds it
        self.env_name: str = env_args["env_name"]
        spec = next((s for s in TASKS.values() if s.env_name == self.env_name), None)
        self.task: str | None = spec.name if spec else None  # short name, None for other envs
        self.max_steps: int = spec.max_steps if spec else OTHER_ENV_MAX_STEPS
        self.action_dim: int = int(env.action_dim)
        self.t = 0  # steps since the last reset
        self.cameras = cameras  # frames added to each observation, None: none rendered
        self.renderer = CameraRenderer(env, cameras) if cameras is not None else None
        self.render_s = 0.0  # seconds spent rendering camera frames since the env was made

    # -- episode control -------------------------------------------------------------------------

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start an episode. With `seed`, the placement is a deterministic function of it."""
        if seed is not None:
            self.env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state
        self.env.reset()
        self.t = 0
        return self.observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool]:
        """Apply one action (Da,) for one control period. Returns (obs, reward, success)."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape[0] != self.action_dim:
            raise ValueError(f"action has {action.shape[0]} dims, the env expects {self.action_dim}")
        _, reward, _, _ = self.env.step(np.clip(action, -1.0, 1.0))
        self.t += 1
        obs = self.observe()
        return obs, float(reward), self.is_success()

    def observe(self) -> dict[str, np.ndarray]:
        """Observations of the current state; `object-state` is also given as `object`.

        `robot0_joint_acc` is left out (also from `robot0_proprio-state`): MuJoCo's qacc depends on the
        last actuator command, which a recorded state does not hold, so it could not be reproduced.
        """
        env = self.env
        env.sim.forward()  # after mj_step, positions still describe the pre-integration state
        env._update_observables(force=True)  # relative-pose sensors read the cache: fill it first
        env._update_observables(force=True)
        obs: dict[str, np.ndarray] = {}
        groups: dict[str, list[np.ndarray]] = {}
        for name, observable in env._observables.items():
            if not (observable.is_enabled() and observable.is_active()) or name in UNREPRODUCIBLE_OBS:
                continue
            value = np.array(observable.obs, dtype=np.float64).reshape(-1)
            obs[name] = value
            groups.setdefault(f"{observable.modality}-state", []).append(value)
        for modality, values in groups.items():
            if modality != "image-state":
                obs[modality] = np.concatenate(values)
        for k in list(obs):
            obs.setdefault(canonical_obs_key(k), obs[k])
        if self.renderer is not None:
            t0 = time.perf_counter()
            obs.update(self.renderer.render())
            self.render_s += time.perf_counter() - t0
        return obs

    def is_success(self) -> bool:
        return bool(self.env._check_success())

    # -- state and model -------------------------------------------------------------------------

    def get_state(self) -> np.ndarray:
        """The flattened MuJoCo state (S,) = [time, qpos, qvel], as robosuite records it."""
        return np.array(self.env.sim.get_state().flatten())

    def set_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Set a flattened state (no stepping) and return its observations."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        expected = self.get_state().shape[0]
        if state.shape[0] != expected:
            raise ValueError(f"state has {state.shape[0]} entries, this env's states have {expected}")
        self.env.sim.set_state_from_flattened(state)
        return self.observe()

    def render_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Set a flattened state (no stepping) and return its camera frames only (no low-dim
        observations): the frames `observe()` gives for that state, bit for bit."""
        if self.renderer is None:
            raise ValueError("this env renders no cameras: build it with cameras=Cameras(...)")
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        expected = self.get_state().shape[0]
        if state.shape[0] != expected:
            raise ValueError(f"state has {state.shape[0]} entries, this env's states have {expected}")
        self.env.sim.set_state_from_flattened(state)
        self.env.sim.forward()
        return self.renderer.render()

    def model_xml(self) -> str:
        """The MuJoCo model as XML, as robosuite's DataCollectionWrapper stores it (`model_file`)."""
        return self.env.sim.model.get_xml()

    def load_model_xml(self, xml: str) -> None:
        """Reload the sim from a recorded model XML (asset paths are remapped to this install)."""
        self.env.reset_from_xml_string(self.env.edit_model_xml(xml))
        self.t = 0

    # -- privileged layout for scripted demonstrators --------------------------------------------

    def layout(self) -> dict[str, Any]:
        """Fixed scene constants (bin, pegs, table height) that scripted demonstrators may use."""
        return env_layout(self.env)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
        self.env.close()


def env_layout(env: Any) -> dict[str, Any]:
    """Fixed scene constants of a robosuite env, as plain lists (JSON-able)."""
    out: dict[str, Any] = {"env_name": type(env).__name__}
    if hasattr(env, "table_offset"):
        out["table_z"] = float(np.asarray(env.table_offset)[2])
    if hasattr(env, "target_bin_placements") and getattr(env, "object_id", None) is not None:
        out["bin_target"] = [float(x) for x in env.target_bin_placements[env.object_id]]
        out["bin_half"] = [float(x) / 4.0 for x in env.bin_size[:2]]  # the compartment's half extents
        out["bin_z"] = float(env.bin2_pos[2])
        out["pick_bin"] = [float(x) for x in env.bin1_pos[:2]]  # bin 1, where the object starts
        out["pick_half"] = [float(x) / 2.0 for x in env.bin_size[:2]]  # to 5 mm inside its walls
    if hasattr(env, "peg1_body_id"):
        peg_id = env.peg1_body_id if getattr(env, "nut_id", 0) == 0 else env.peg2_body_id
        out["peg_pos"] = [float(x) for x in env.sim.data.body_xpos[peg_id]]
    return out
