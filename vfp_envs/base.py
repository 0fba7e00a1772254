"""Shared machinery for the suite's MuJoCo environments.

Every ``vfp/*`` environment follows one contract: flat float32 Box
spaces, ``info["is_success"]`` and ``info["mode"]`` on every step (reset included), all
randomness from ``self.np_random``, a renderer created lazily on the first ``render()`` call so
that async vector envs can pickle the env, and bad actions rejected *before* the simulator is
touched.
"""

from __future__ import annotations

import math
import numbers
from importlib import resources
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from vfp_envs.task import MultiModalTask


def load_model(asset_name: str) -> mujoco.MjModel:
    """Load an MJCF model shipped in ``vfp_envs/assets``."""
    path = resources.files("vfp_envs") / "assets" / asset_name
    with resources.as_file(path) as file:
        return mujoco.MjModel.from_xml_path(str(file))


def table_scene(model_name: str, timestep: float) -> mujoco.MjSpec:
    """A new scene of the tasks composed in code (boxes, bimanual): radian angles, automatic
    limits, the ``implicitfast`` integrator at ``timestep`` seconds, a 640 x 640 offscreen
    buffer without shadows, and the checker-textured ``table`` material (no table geom: its size
    and friction are the task's)."""
    spec = mujoco.MjSpec()
    spec.modelname = model_name
    spec.compiler.degree = False
    spec.compiler.autolimits = True
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.global_.offwidth = spec.visual.global_.offheight = 640
    spec.visual.quality.shadowsize = 0
    spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.93, 0.93, 0.93],
        rgb2=[0.86, 0.86, 0.86],
        width=256,
        height=256,
    )
    table = spec.add_material(name="table", texrepeat=[8, 8])
    table.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    return spec


def add_top_light(spec: mujoco.MjSpec, height: float) -> None:
    """A directional light straight down from ``height`` metres above (0.5, 0), no shadows."""
    spec.worldbody.add_light(
        pos=[0.5, 0.0, height], dir=[0, 0, -1], directional=True, castshadow=False
    )


def add_camera(
    spec: mujoco.MjSpec, name: str, pos: tuple, xyaxes: tuple, fovy: float
) -> mujoco.MjsCamera:
    """A fixed world camera at ``pos`` oriented by its image ``xyaxes`` (MJCF's ``xyaxes``)."""
    camera = spec.worldbody.add_camera(name=name, pos=list(pos), fovy=fovy)
    camera.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    camera.alt.xyaxes = list(xyaxes)
    return camera


def add_position_actuator(
    spec: mujoco.MjSpec, joint: str, kp: float, name: str | None = None, **limits: Any
) -> mujoco.MjsActuator:
    """A position servo of stiffness ``kp`` on ``joint`` (MJCF's ``<position>``, no damping
    term); ``limits`` are actuator attributes such as ``ctrlrange`` or ``forcerange``."""
    actuator = spec.add_actuator(
        name=joint if name is None else name,
        target=joint,
        trntype=mujoco.mjtTrn.mjTRN_JOINT,
        biastype=mujoco.mjtBias.mjBIAS_AFFINE,
        **limits,
    )
    actuator.gainprm[0] = kp
    actuator.biasprm[1] = -kp
    return actuator


def check_render_mode(render_mode: str | None, supported: list[str]) -> None:
    """``ValueError`` unless ``render_mode`` is ``None`` or one of ``supported``."""
    if render_mode is not None and render_mode not in supported:
        raise ValueError(
            f"render_mode={render_mode!r} is not supported; expected one of {supported} or None"
        )


def validated_action(action: Any, space: gym.spaces.Box, owner: str) -> list[float]:
    """``action`` as a flat list of floats, or ``ValueError`` naming the expected shape (wrong
    shape) or the values (NaN / inf) - before any simulator is touched. ``owner`` names the env
    in the message. A list rather than an array because the envs' ``step`` reads single
    values, which is faster from a list than from numpy."""
    shape = action.shape if type(action) is np.ndarray else np.shape(action)
    if shape != space.shape:
        raise ValueError(
            f"action has shape {shape}; expected {space.shape} ({owner} action space {space})"
        )
    if type(action) is np.ndarray and action.dtype.kind == "f":
        values = action.ravel().tolist()  # the same floats as via float64, 4x faster
    else:
        values = np.asarray(action, dtype=np.float64).ravel().tolist()
    if not all(map(math.isfinite, values)):
        raise ValueError(f"action {values} contains NaN or inf; the state was not changed")
    return values


#: Index of MuJoCo's bad-acceleration warning in ``MjData.warning``.
_BADQACC = int(mujoco.mjtWarning.mjWARN_BADQACC)
#: Attributes of :class:`MujocoTaskEnv` that are views into its ``MjData``.
_VIEWS = ("_qpos", "_ctrl", "_warnings")


class ActionNoise:
    """DART perturbations (for recording demonstrations) of an env's executed actions: the env
    calls :meth:`_setup_noise` in its constructor, :meth:`_reset_noise` on reset and
    :meth:`_perturb` on the action it executes (needs ``_validate_action`` and ``np_random``)."""

    #: Action entries the perturbation moves (the position deltas; not e.g. a grip command).
    noise_axes: tuple[int, ...] = ()
    #: Unit of ``action_noise`` in error messages (the perturbed action entries' unit).
    noise_unit: str = "metres"

    def _setup_noise(self, action_noise: Any, noise_hold: Any, max_noise: float) -> None:
        """Validate and keep ``action_noise`` (std per axis, in ``[0, max_noise]``) and
        ``noise_hold`` (steps a draw is held, int >= 1); see :meth:`_perturb`."""
        if isinstance(action_noise, bool) or not isinstance(action_noise, numbers.Real):
            raise ValueError(f"action_noise={action_noise!r} must be a number in [0, {max_noise}]")
        if not (np.isfinite(action_noise) and 0.0 <= action_noise <= max_noise):
            raise ValueError(
                f"action_noise={action_noise!r} must be in [0, {max_noise}] {self.noise_unit}"
            )
        if isinstance(noise_hold, bool) or not isinstance(noise_hold, int) or noise_hold < 1:
            raise ValueError(f"noise_hold={noise_hold!r} must be an int >= 1")
        self.action_noise, self.noise_hold = float(action_noise), noise_hold
        self._reset_noise()

    def _reset_noise(self) -> None:
        """Forget the held perturbation: the next :meth:`_perturb` draws a new one."""
        self._noise, self._noise_age = np.zeros(len(self.noise_axes)), self.noise_hold

    def _perturb(self, action: Any) -> Any:
        """``action`` plus the DART perturbation (Laskey et al. 2017) on ``noise_axes``: a normal
        draw of std ``action_noise`` per axis from ``np_random``, redrawn every ``noise_hold``
        steps; ``action`` itself when ``action_noise`` is 0. A bad action raises ``ValueError``
        before any noise is drawn or state changes."""
        if self.action_noise <= 0:
            return action
        values = np.asarray(self._validate_action(action), dtype=np.float64)
        if self._noise_age >= self.noise_hold:
            self._noise = self.np_random.normal(0.0, self.action_noise, len(self.noise_axes))
            self._noise_age = 0
        self._noise_age += 1
        values[list(self.noise_axes)] += self._noise
        return values


class MujocoTaskEnv(ActionNoise, MultiModalTask, gym.Env):
    """Base class of the suite's MuJoCo tasks: model, stepping, validation and rendering.

    Subclasses build the observation, success and mode logic; this class owns the simulator.
    It is deliberately leaner than Gymnasium's ``MujocoEnv`` (one ``mj_step`` call per env step
    with ``nstep=frame_skip``, no per-step allocations beyond the observation) because
    benchmark-scale rollouts are dominated by per-step Python overhead.

    Args:
        asset: MJCF file name inside ``vfp_envs/assets``, or a compiled ``mujoco.MjModel``
            (tasks whose scene depends on arguments compose it with ``mujoco.MjSpec``).
        frame_skip: physics steps per env step.
        render_mode: ``None`` or ``"rgb_array"``.
        width, height: size of rendered frames in pixels.
        camera: name of the MJCF camera used for ``rgb_array`` frames.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 100}
    #: Number of behaviour modes of the task; set by subclasses.
    num_modes: int = 0
    #: Readable name of every mode id ``0 .. num_modes - 1``.
    mode_names: tuple[str, ...] = ()

    def __init__(
        self,
        asset: str | mujoco.MjModel,
        frame_skip: int,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        camera: str = "top",
    ) -> None:
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.model = asset if isinstance(asset, mujoco.MjModel) else load_model(asset)
        self.data = mujoco.MjData(self.model)
        self._cache_views()
        self.frame_skip = int(frame_skip)
        self.dt = self.model.opt.timestep * self.frame_skip
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.dt))}
        self.render_mode = render_mode
        self.width, self.height, self.camera = width, height, camera
        self._renderer: mujoco.Renderer | None = None

    # -- validation -------------------------------------------------------------------------
    def _validate_action(self, action: Any) -> list[float]:
        """:func:`validated_action` against this env's action space."""
        return validated_action(action, self.action_space, type(self).__name__)

    # -- simulation -------------------------------------------------------------------------
    def _simulate(self) -> None:
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)

    def _simulate_checked(self) -> None:
        """:meth:`_simulate`, then ``RuntimeError`` if MuJoCo flagged a bad acceleration
        (an unstable contact) during it: the state is then meaningless, reset the env."""
        before = int(self._warnings[_BADQACC])
        self._simulate()
        if self._warnings[_BADQACC] != before:
            raise RuntimeError(
                f"{type(self).__name__}: MuJoCo became unstable (bad qacc) at time "
                f"{self.data.time:.3f}s; reset the env"
            )

    def _reset_simulation(self) -> None:
        mujoco.mj_resetData(self.model, self.data)

    # -- rendering --------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """Return an ``(height, width, 3)`` uint8 frame from the task camera (``rgb_array``)."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width)
            self.close_at_exit()
        self._renderer.update_scene(self.data, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        # A live GL context cannot be pickled; async vector envs rebuild it lazily.
        state = self.__dict__.copy()
        state["_renderer"] = None
        for name in _VIEWS:
            del state[name]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._cache_views()

    def _cache_views(self) -> None:
        # Attribute access on MjData builds a new array (or warning struct) each time; the step
        # reads these, so keep views (rebuilt after unpickling: a view does not survive it).
        self._qpos, self._ctrl = self.data.qpos, self.data.ctrl
        self._warnings = self.data.warning.number
