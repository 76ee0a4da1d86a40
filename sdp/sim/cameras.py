"""Camera frames from a robosuite env: only the cameras asked for, once per state, upright.

`CameraRenderer(sim_env, cameras).render()` renders each camera of `cameras` from the simulator's
current state and returns `{"<camera>_image": (H, W, 3) uint8}`. Why not robosuite's own camera
observables (`use_camera_obs=True`): they render every camera at every control step inside
`env.step()`, and again at every refresh, and SimEnv refreshes its observables twice per state (see
sdp.sim.envs); here each camera is rendered once per observed state.

The frames are a pure function of the state (and the visual model): rendering reads the simulation
and never writes it, so a frame rendered live equals the frame rendered later from the recorded
state (tests/sdp/sim/test_cameras.py checks it bit for bit).

Conventions:
- Upright frames, row 0 the top of the picture, as robomimic stores them: robosuite renders with
  OpenGL's bottom-up rows (macros.IMAGE_CONVENTION "opengl") and robomimic's EnvRobosuite flips each
  frame (`[::-1]`) before it is written to a dataset. So here.
- The render options (RenderOptions) are recorded in the file's env_args (`render_options`), and
  replay and evaluation render with the same ones. A file without them was rendered by robosuite's
  defaults (ROBOSUITE_DEFAULTS).

The speed-ups (benchmarks/render.py measures each one): an offscreen buffer of the frame's size
instead of robosuite's 640x480, no multisampling, and no reflection, skybox or shadow passes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from sdp.data.types import image_key

DEFAULT_CAMERAS = ("agentview", "robot0_eye_in_hand")  # robomimic's two cameras
DEFAULT_IMAGE_SIZE = 84  # robomimic's image datasets are 84x84


@dataclass(frozen=True)
class RenderOptions:
    """What MuJoCo draws besides the geometry. Each pass costs time on a software renderer."""

    shadows: bool = False  # shadow maps of lights that cast them (mjRND_SHADOW)
    reflections: bool = False  # mirrored scene pass for reflective materials (mjRND_REFLECTION)
    skybox: bool = False  # the skybox texture behind the scene (mjRND_SKYBOX)
    scene_lights: bool = True  # the model's own lights; off leaves the camera's headlight only
    multisample: bool = False  # 4x multisample antialiasing of the offscreen buffer (robosuite: on)
    frame_sized_buffer: bool = True  # offscreen buffer of the frame's size, not robosuite's 640x480

    def to_json(self) -> dict[str, bool]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RenderOptions:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown render options {unknown}: expected some of {sorted(known)}")
        return cls(**{k: bool(v) for k, v in data.items()})


# what robosuite draws when nobody says otherwise (files made by other tools were rendered so)
ROBOSUITE_DEFAULTS = RenderOptions(
    shadows=True, reflections=True, skybox=True, scene_lights=True, multisample=True, frame_sized_buffer=False
)


@dataclass(frozen=True)
class Cameras:
    """Which cameras to render, at what size, with what options."""

    names: tuple[str, ...] = DEFAULT_CAMERAS  # robosuite camera names, e.g. agentview
    height: int = DEFAULT_IMAGE_SIZE  # frame rows
    width: int = DEFAULT_IMAGE_SIZE  # frame columns
    options: RenderOptions = field(default_factory=RenderOptions)  # passes drawn

    def __post_init__(self) -> None:
        names = tuple(self.names)
        object.__setattr__(self, "names", names)
        if not names or any(not n for n in names):
            raise ValueError("cameras need at least one camera name")
        if len(set(names)) != len(names):
            raise ValueError(f"camera names repeat: {list(names)}")
        if self.height < 1 or self.width < 1:
            raise ValueError(f"image size must be positive, got {self.height}x{self.width}")

    @property
    def keys(self) -> tuple[str, ...]:
        """The observation keys of the frames: `agentview` -> `agentview_image`."""
        return tuple(image_key(n) for n in self.names)

    def record(self, env_args: dict[str, Any]) -> dict[str, Any]:
        """env_args with these cameras recorded as robomimic records them (camera_names,
        camera_heights, camera_widths, use_camera_obs in env_kwargs) plus `render_options`."""
        out = {**env_args, "render_options": self.options.to_json()}
        out["env_kwargs"] = {
            **env_args.get("env_kwargs", {}),
            "use_camera_obs": True,
            "has_offscreen_renderer": True,
            "camera_names": list(self.names),
            "camera_heights": self.height,
            "camera_widths": self.width,
        }
        return out

    @classmethod
    def from_env_args(cls, env_args: dict[str, Any]) -> Cameras | None:
        """The cameras an env_args records (see `record`), None if it records none."""
        kwargs = env_args.get("env_kwargs", {}) or {}
        names = kwargs.get("camera_names")
        if not kwargs.get("use_camera_obs") or not names:
            return None
        names = [names] if isinstance(names, str) else list(names)
        height = _one_size(kwargs.get("camera_heights", 256), "camera_heights")
        width = _one_size(kwargs.get("camera_widths", 256), "camera_widths")
        raw = env_args.get("render_options")
        options = ROBOSUITE_DEFAULTS if raw is None else RenderOptions.from_json(raw)
        return cls(tuple(names), height, width, options)


def _one_size(value: Any, what: str) -> int:
    """robosuite takes one size for all cameras or one per camera; this module renders one size."""
    values = set(value) if isinstance(value, list | tuple) else {value}
    if len(values) != 1:
        raise ValueError(f"{what} differ between cameras ({sorted(values)}): one size for all is supported")
    return int(values.pop())


def parse_cameras(text: str) -> tuple[str, ...]:
    """`agentview,robot0_eye_in_hand` -> ("agentview", "robot0_eye_in_hand")."""
    return tuple(n.strip() for n in text.split(",") if n.strip())


class CameraRenderer:
    """Renders `cameras` from a robosuite env's current state, with its own offscreen context."""

    def __init__(self, env: Any, cameras: Cameras):
        self.env = env  # the robosuite env (SimEnv.env)
        self.cameras = cameras
        self._sim: Any = None  # the sim the context was made for; robosuite replaces it on an XML reset
        self._ctx: Any = None  # that context (also the sim's own, unless someone replaced it)
        have = list(env.sim.model.camera_names)
        missing = [n for n in cameras.names if n not in have]
        if missing:
            raise ValueError(f"no camera {missing[0]!r} in {type(env).__name__}: it has {have}")

    def render(self) -> dict[str, np.ndarray]:
        """{"<camera>_image": (H, W, 3) uint8, upright} for the current state (after sim.forward())."""
        sim, cams = self.env.sim, self.cameras
        if sim is not self._sim:  # the new context becomes the sim's own (robosuite's constructor)
            self._ctx = offscreen_context(self.env, sim, cams.options, cams.width, cams.height)
            self._sim = sim
        return {image_key(n): draw(self._ctx, n, cams.width, cams.height, cams.options) for n in cams.names}

    def close(self) -> None:
        if self._sim is not None:
            if self._sim._render_context_offscreen is self._ctx:
                self._sim._render_context_offscreen = None  # frees the GL context
            self._sim = self._ctx = None


def offscreen_context(env: Any, sim: Any, options: RenderOptions, width: int, height: int) -> Any:
    """A robosuite offscreen GL context for `sim` (of robosuite env `env`) that draws what `options`
    say, visual meshes only, with a buffer of width x height (or robosuite's 640x480).

    robosuite's constructor also makes it the sim's context (`sim._render_context_offscreen`); a
    caller that wants a context beside that one puts the old one back (sdp.sim.evaluate's video).
    """
    import mujoco
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    model = sim.model._model
    vis = (model.vis.global_.offwidth, model.vis.global_.offheight, model.vis.quality.offsamples)
    try:  # the context reads these once, when it is made; the model keeps its own values
        if options.frame_sized_buffer:
            model.vis.global_.offwidth, model.vis.global_.offheight = width, height
        if not options.multisample:
            model.vis.quality.offsamples = 0
        size = (width, height) if options.frame_sized_buffer else (640, 480)  # robosuite's default GL buffer
        ctx = MjRenderContextOffscreen(sim, device_id=-1, max_width=size[0], max_height=size[1])
    finally:
        model.vis.global_.offwidth, model.vis.global_.offheight, model.vis.quality.offsamples = vis
    # as robosuite sets its own context at reset: visual meshes, not collision ones
    ctx.vopt.geomgroup[0] = int(bool(getattr(env, "render_collision_mesh", False)))
    ctx.vopt.geomgroup[1] = int(bool(getattr(env, "render_visual_mesh", True)))
    flags = mujoco.mjtRndFlag
    ctx.scn.flags[flags.mjRND_SHADOW] = int(options.shadows)
    ctx.scn.flags[flags.mjRND_REFLECTION] = int(options.reflections)
    ctx.scn.flags[flags.mjRND_SKYBOX] = int(options.skybox)
    return ctx


def draw(ctx: Any, camera: str, width: int, height: int, options: RenderOptions) -> np.ndarray:
    """One frame of `camera` through `ctx`, (height, width, 3) uint8, upright: what `sim.render`
    does, with this context made current first (several contexts may live in one process)."""
    from robosuite.utils.binding_utils import _MjSim_render_lock

    sim = ctx.sim
    ctx.gl_ctx.make_current()
    model = sim.model._model
    saved = None
    if not options.scene_lights and model.nlight:
        saved = model.light_active.copy()
        model.light_active[:] = 0  # restored below: the model (and its XML) stays as it was
    try:
        with _MjSim_render_lock:
            ctx.render(width=width, height=height, camera_id=sim.model.camera_name2id(camera))
            img = ctx.read_pixels(width, height)
        return np.ascontiguousarray(img[::-1])
    finally:
        if saved is not None:
            model.light_active[:] = saved
