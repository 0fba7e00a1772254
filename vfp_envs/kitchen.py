"""``vfp/Kitchen-v0`` / ``vfp/Kitchen-v1``: Franka Kitchen (Gymnasium-Robotics
``FrankaKitchen-v1``), seven tasks, modes = which task is done first; v0 acts in joint
velocities, v1 in absolute joint positions."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from vfp_envs.base import ActionNoise, check_render_mode, validated_action
from vfp_envs.task import MultiModalTask, TaskSpec

#: The seven tasks, in the fixed order that defines task (and mode) indices.
TASKS = (
    "microwave",
    "kettle",
    "light switch",
    "slide cabinet",
    "hinge cabinet",
    "bottom burner",
    "top burner",
)
#: An episode succeeds (and terminates) once this many tasks are completed (fewer when the
#: env is made with fewer ``tasks``: then all of them).
SUCCESS_TASKS = 4
#: Perturbed starts (``reset(options={"perturb": 1.0})``): uniform half-ranges of the offsets
#: added to the seven arm joints (rad) and to the kettle's x, y position (m), times the scale.
PERTURB_JOINTS = 0.05
PERTURB_KETTLE_XY = 0.02
#: qpos indices of the kettle's x, y (its free joint starts at qpos 23).
KETTLE_XY_QPOS = (23, 24)

OBS_DIM = 59
#: The observation modes (``obs_type``): the wrapped env's full observation, or its joint
#: positions only (robot and objects; Diffusion Policy's low-dimensional Kitchen observation).
OBS_TYPES = ("full", "positions")
#: Indices of the full observation that ``obs_type="positions"`` keeps: robot qpos (0-8) and
#: object qpos (18-38).
POSITION_OBS = np.r_[0:9, 18:39]
ACTION_DIM = 9
#: The action modes (``action_type``): normalised joint velocities (the wrapped env's action)
#: or absolute joint positions.
ACTION_TYPES = ("joint_velocity", "joint_position")
#: Setpoint limits of the nine position servos (arm joints 1-7 in rad, fingers in m): the
#: tighter of the wrapped env's ``franka_config.xml`` ``pos_bound`` (it clips its control to
#: them) and the actuators' ``ctrlrange`` (MuJoCo clamps to it); the ``joint_position`` action
#: space. A setpoint may lie past a joint's travel (joint 2's ends at -1.763 rad, and the start
#: posture is beyond it, at -1.768): it presses the joint against its limit, as holding a
#: joint there against gravity needs.
JOINT_LIMITS = np.array(
    [
        [-2.9, 2.9],
        [-1.8, 1.8],
        [-2.9, 2.9],
        [-3.1, 0.0],
        [-2.9, 2.9],
        [0.0, 2.1817],
        [-2.9, 2.9],
        [0.0, 0.04],
        [0.0, 0.04],
    ]
)
#: Largest setpoint change of one step (rad): the wrapped env's ``clip(2 a) * dt``, dt = 0.08 s.
MAX_JOINT_STEP = 0.16
#: Largest ``action_noise`` per action type (a perturbation of one full step's reach).
MAX_NOISE = {"joint_velocity": 1.0, "joint_position": MAX_JOINT_STEP}
#: ``vfp/Kitchen-v1``'s demo recording: DART noise std on the arm targets (rad; 0.075 in the
#: joint-velocity action's unit).
DART_NOISE = 0.012


def _check_mode(name: str, value: str, valid: tuple[str, ...], kind: str) -> str:
    """``value`` itself, or ``ValueError`` naming the argument and listing the valid modes."""
    if value not in valid:
        raise ValueError(
            f"{name}={value!r} is not a Kitchen {kind} mode; expected one of {list(valid)}"
        )
    return value


def check_action_type(action_type: str) -> str:
    """``action_type`` itself, or ``ValueError`` listing the Kitchen action modes."""
    return _check_mode("action_type", action_type, ACTION_TYPES, "action")


def check_obs_type(obs_type: str) -> str:
    """``obs_type`` itself, or ``ValueError`` listing the Kitchen observation modes."""
    return _check_mode("obs_type", obs_type, OBS_TYPES, "observation")


#: The site each task's object is handled at (the expert's grasp / push reference), for
#: rollout diagnostics: the hand's distance to the task it is working on.
TASK_SITES = {
    "microwave": "microhandle_site",
    "kettle": "kettle_site",
    "light switch": "light_site",
    "slide cabinet": "slide_site",
    "hinge cabinet": "hinge_site2",
    "bottom burner": "knob2_site",
    "top burner": "knob4_site",
}


def _wrapped_class():
    # Imported lazily: gymnasium_robotics takes ~1 s to import, and only this env needs it.
    from gymnasium_robotics.envs.franka_kitchen import KitchenEnv

    return KitchenEnv


def kitchen_model_path() -> Path:
    """Path of the MJCF model ``FrankaKitchen-v1`` loads (experts build their own kinematics
    from it)."""
    import gymnasium_robotics.envs.franka_kitchen as fk

    path = Path(fk.__file__).parent.parent / "assets/kitchen_franka/kitchen_assets"
    return (path / "kitchen_env_model.xml").resolve()


class KitchenEnv(ActionNoise, MultiModalTask, gym.Env):
    """Franka Kitchen with seven tasks; the behaviour mode is the task done first.

    ## Description
    A thin wrapper of Gymnasium-Robotics' ``FrankaKitchen-v1`` (gymnasium-robotics 1.4.2; the
    D4RL / Relay Policy Learning kitchen: a 9-DoF Franka Panda in front of a microwave, a
    kettle, a light switch, a slide cabinet, a hinge cabinet and four oven knobs). All seven
    tasks are active; the wrapped env never terminates by itself
    (``terminate_on_tasks_completed=False``), this env decides. A task is completed when its
    object joints are within 0.3 (Euclidean norm) of the goal, as in the wrapped env; a
    completed task stays counted even if it is undone later.

    ## Action space
    Nine entries in one of two modes, ``action_type``:

    ``"joint_velocity"`` (v0's default): `Box(-1, 1, (9,), float32)`, the wrapped env's own
    joint-velocity commands. The simulator's position servos get
    ``ctrl = observed qpos + 2 * a * dt`` (dt = 0.08 s), so one step moves an arm joint's
    setpoint by at most 0.16 rad.

    | index | action                               | range   |
    |-------|--------------------------------------|---------|
    | 0-6   | arm joints 1-7 velocity              | [-1, 1] |
    | 7, 8  | finger joints (+1 opens, -1 closes)  | [-1, 1] |

    ``"joint_position"`` (v1's default): `Box(low, high, (9,), float32)` with the servos'
    setpoint limits :data:`JOINT_LIMITS` as bounds: the absolute position every joint's servo
    is to hold. Each step the target goes to the wrapped env as the velocity command
    ``(target - observed qpos) / (2 dt)``, so the setpoint *is* the target when that lies
    within 0.16 rad of the observed position, and moves 0.16 rad towards it otherwise (the
    wrapped env's top speed); the damped joint follows over a few steps. Where gravity loads a
    joint it settles short of its setpoint by the servo's steady-state error
    (``qfrc_bias / kp``); a target may include it. The fingers take targets too (not ``±1``):
    every entry is then a servo setpoint, the action a posture that does not depend on the
    observation; the expert's open / closed hand are 0.04 / 0, exactly what ``+1`` / ``-1``
    command in the velocity mode.

    | index | action                                 | range                    |
    |-------|----------------------------------------|--------------------------|
    | 0-6   | arm joints 1-7 target position (rad)   | ``JOINT_LIMITS[:7]``     |
    | 7, 8  | finger joints target position (m)      | [0, 0.04] (0.04 = open)  |

    Values outside the range are clipped (joint-position targets to the joint limits). A
    wrong shape or a NaN/inf raises ``ValueError`` and leaves the simulator untouched.

    ## Observation space
    ``obs_type="full"`` (the default): `Box(-inf, inf, (59,), float32)`, the wrapped env's
    ``observation`` entry (noisy: about 1e-3 on robot joints, 5e-5 on objects).
    ``obs_type="positions"``: `Box(-inf, inf, (30,), float32)`, its joint positions only
    (indices 0-8 and 18-38 below, :data:`POSITION_OBS`), as Diffusion Policy's Kitchen
    observation.

    | index | observation                                    | unit      |
    |-------|------------------------------------------------|-----------|
    | 0-6   | arm joint positions                            | rad       |
    | 7, 8  | finger joint positions (0 .. 0.04)             | m         |
    | 9-15  | arm joint velocities                           | rad/s     |
    | 16, 17| finger joint velocities                        | m/s       |
    | 18-21 | bottom-right / bottom-left burner knob + slide (qpos 9-12)  | rad, m |
    | 22-25 | top-right / top-left burner knob + slide (qpos 13-16)       | rad, m |
    | 26, 27| light switch, light (qpos 17-18)               | rad, m    |
    | 28    | slide cabinet door (qpos 19)                   | m         |
    | 29, 30| left, right hinge cabinet door (qpos 20-21)    | rad       |
    | 31    | microwave door (qpos 22)                       | rad       |
    | 32-38 | kettle position xyz and quaternion wxyz (qpos 23-29) | m, -  |
    | 39-58 | velocities of the object joints above (qvel 9-28)     | /s    |

    Task completion reads: bottom burner qpos 11-12 (obs 20-21), top burner qpos 15-16
    (obs 24-25), light switch qpos 17-18, slide cabinet qpos 19, hinge cabinet qpos 20-21,
    microwave qpos 22, kettle qpos 23-29.

    ## Rewards and success
    Reward per step = number of tasks newly completed on that step. ``info["is_success"]`` is
    True once 4 tasks are completed (all of ``tasks`` when fewer are given); the episode then
    *terminates* (success is the end of a demonstration: the remaining tasks are not asked
    for). Registered with ``max_episode_steps=650`` (truncation).

    ## Modes
    ``info["mode"]`` is -1 until a task is completed, then the index in ``TASKS`` of the
    first completed task (7 modes, ``mode_names`` = the task names). The full sequence is in
    ``info["completion_order"]`` (tuple of task indices) and ``info["tasks_completed"]``
    (list of names), for sequence statistics. Tasks completed on the same step are ordered
    by their index.

    ## Arguments
    - ``tasks``: the tasks that count (a subset of the seven names; default all seven). An
      unknown name raises ``ValueError`` listing the seven.
    - ``action_type``: ``"joint_velocity"`` (default of ``vfp/Kitchen-v0``) or
      ``"joint_position"`` (default of ``vfp/Kitchen-v1``); see Action space. Anything else
      raises ``ValueError`` listing both.
    - ``obs_type``: ``"full"`` (default) or ``"positions"``; see Observation space.
    - ``action_noise``, ``noise_hold``: DART perturbations, for recording demonstrations
      (Laskey et al. 2017): a normal draw of std ``action_noise`` per arm entry (0-6, in the
      action's unit: normalised velocity up to 1, or rad of target up to 0.16) from
      ``np_random``, redrawn every ``noise_hold`` steps (default 1) and added to the *executed*
      action before clipping; the fingers are not perturbed. Default 0: none. ``step`` is given,
      and datasets record, the clean action.
    - ``render_mode``: ``None`` or ``"rgb_array"`` (the wrapped env's camera, headless with
      ``MUJOCO_GL=egl``; the GL context is created on the first ``render()``).
    - ``width``, ``height``: frame size in pixels (default 480 x 480).

    ## Reset options
    ``reset(options={"perturb": s})`` (``s`` a float, ``True`` = 1.0) starts from a perturbed
    state: every arm joint offset uniformly by ``±0.05 s`` rad and the kettle by ``±0.02 s`` m
    in x and y, drawn from ``self.np_random`` (same seed, same start). The default start is
    the wrapped env's fixed initial state.

    ## Version history
    - v0: initial release (joint-velocity actions).
    - v1: joint-position actions by default (``action_type="joint_position"``: absolute
      targets of the seven arm joints and the two fingers) and DART-recorded demos (its
      ``TaskSpec.demo_env_kwargs``: ``action_noise`` of :data:`DART_NOISE` rad on the arm
      targets; datasets ``vfp/kitchen/scripted-v1``). Tasks, observations, rewards, success,
      modes and the 650-step limit are v0's.
    - v2: the env is v1's; its demos follow 14 fixed task sequences, two per first task
      (``demos.experts.kitchen.TASK_SEQUENCES``), as the human Kitchen data repeats a few
      dozen sequences, instead of random 4-of-7 orders (datasets ``vfp/kitchen/scripted-v2``).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 12}
    num_modes = len(TASKS)
    mode_names = TASKS
    #: What an episode's return counts (``vfp compare`` reports its mean, the paper's column).
    return_label = "tasks / episode"
    #: Evaluations report p1-p4: the share of episodes completing at least 1, 2, 3, 4 tasks.
    return_levels = SUCCESS_TASKS
    #: The evaluator's mode statistics (entropy over the first task) count every episode that
    #: completed a task, not only successful ones (a first task is a choice made either way).
    modes_need_success = False
    task_spec = TaskSpec(
        expert="demos.experts.kitchen:KitchenExpert",
        dataset_name="kitchen",
        vectorization_mode="async",  # a ~2 ms step: workers pay (docs/scaling.md)
    )
    #: DART perturbs the arm entries only.
    noise_axes = tuple(range(7))

    def __init__(
        self,
        tasks: tuple[str, ...] | list[str] = TASKS,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        action_type: str = "joint_velocity",
        action_noise: float = 0.0,
        noise_hold: int = 1,
        obs_type: str = "full",
    ) -> None:
        self.action_type = check_action_type(action_type)
        self.obs_type = check_obs_type(obs_type)
        self._obs_index = POSITION_OBS if obs_type == "positions" else slice(None)
        self.noise_unit = "rad" if action_type == "joint_position" else "(normalised velocity)"
        self._setup_noise(action_noise, noise_hold, MAX_NOISE[action_type])
        tasks = (tasks,) if isinstance(tasks, str) else tuple(tasks)
        unknown = [t for t in tasks if t not in TASKS]
        if unknown or not tasks or len(set(tasks)) != len(tasks):
            raise ValueError(
                f"tasks={list(tasks)!r} is not a non-empty set of Kitchen tasks "
                f"(unknown: {unknown}); expected distinct names among {list(TASKS)}"
            )
        check_render_mode(render_mode, self.metadata["render_modes"])
        self.tasks = tuple(t for t in TASKS if t in tasks)
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.success_tasks = min(SUCCESS_TASKS, len(self.tasks))
        self._kitchen = self._make_wrapped()
        self._robot = self._kitchen.robot_env
        self._init_qpos = np.array(self._robot.init_qpos, dtype=np.float64)
        self.dt = float(self._robot.dt)
        obs_dim = len(POSITION_OBS) if obs_type == "positions" else OBS_DIM
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
        if action_type == "joint_velocity":
            self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        else:
            low, high = JOINT_LIMITS.T.astype(np.float32)
            self.action_space = spaces.Box(low, high, dtype=np.float32)
        # The wrapped env's command scale: ctrl = observed qpos + clip(a, -1, 1) * reach.
        self._reach = np.asarray(self._robot.act_rng, dtype=np.float64) * self.dt
        self._order: list[int] = []

    @property
    def model(self) -> mujoco.MjModel:
        """The wrapped env's ``MjModel`` (read-only use: tests, rendering)."""
        return self._kitchen.model

    @property
    def data(self) -> mujoco.MjData:
        """The wrapped env's ``MjData``."""
        return self._kitchen.data

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        scale = float(options.pop("perturb", 0.0))
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; expected 'perturb'")
        qpos = self._init_qpos.copy()
        if scale:
            qpos[:7] += self.np_random.uniform(-1, 1, 7) * PERTURB_JOINTS * scale
            qpos[list(KETTLE_XY_QPOS)] += self.np_random.uniform(-1, 1, 2) * (
                PERTURB_KETTLE_XY * scale
            )
        self._robot.init_qpos = qpos
        # The wrapped env's observation noise comes from its own generator: seed it from ours,
        # so one seed fixes the whole episode and seedless resets continue deterministically.
        obs, _ = self._kitchen.reset(seed=int(self.np_random.integers(2**31 - 1)))
        self._order = []
        self._reset_noise()
        return self._observation(obs), self._get_info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = self._perturb(self._validate_action(action))
        if self.action_type == "joint_velocity":
            command = np.clip(action, -1.0, 1.0)
        else:
            command = self._velocity_command(action)
        obs, _, _, _, info = self._kitchen.step(command)
        new = sorted(TASKS.index(t) for t in info["step_task_completions"])
        self._order.extend(i for i in new if i not in self._order)
        info = self._get_info()
        return (
            self._observation(obs),
            float(len(new)),
            info["is_success"],
            False,
            info,
        )

    def render(self) -> np.ndarray | None:
        """An ``(height, width, 3)`` uint8 frame from the wrapped env's camera."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        frame = self._kitchen.render()
        self.close_at_exit()
        return frame

    def close(self) -> None:
        self._kitchen.close()

    def task_distances(self) -> dict[str, float]:
        """Each task's distance to its goal, the wrapped env's completion measure (a task
        completes when it falls below 0.3): the norm of its object joints' offset from the goal."""
        from gymnasium_robotics.envs.franka_kitchen import kitchen_env as wrapped

        qpos = self.data.qpos
        return {
            t: float(
                np.linalg.norm(qpos[wrapped.OBS_ELEMENT_INDICES[t]] - wrapped.OBS_ELEMENT_GOALS[t])
            )
            for t in self.tasks
        }

    def decision_point(self, observation: np.ndarray, mode: int) -> tuple[int, int]:
        """``(0, mode)`` while no task's objects are at their goal in ``observation``, ``(1, -1)``
        once one is: Kitchen's mode, the first task, is chosen before any task completes (the
        wrapped env's test: joint offset from the goal under 0.3). ``vfp diagnose`` and
        ``vfp demos ambiguity`` report the first-task choice under decision 0."""
        from gymnasium_robotics.envs.franka_kitchen import kitchen_env as wrapped

        obs = np.asarray(observation)
        # Object joint j of the wrapped qpos (j >= 9) sits at 18 + j - 9 in the full
        # observation and at 9 + j - 9 in the positions one.
        offset = (9 if self.obs_type == "positions" else 18) - 9
        for task in self.tasks:
            at = obs[wrapped.OBS_ELEMENT_INDICES[task] + offset]
            if np.linalg.norm(at - wrapped.OBS_ELEMENT_GOALS[task]) < wrapped.BONUS_THRESH:
                return 1, -1
        return 0, mode

    def hand_to_sites(self) -> dict[str, float]:
        """Distance (m) of the hand (``end_effector`` site) to each task's :data:`TASK_SITES`."""
        hand = self.data.site("end_effector").xpos
        return {
            t: float(np.linalg.norm(self.data.site(TASK_SITES[t]).xpos - hand)) for t in self.tasks
        }

    # -- helpers ----------------------------------------------------------------------------
    def _observation(self, obs: dict[str, Any]) -> np.ndarray:
        return obs["observation"][self._obs_index].astype(np.float32)

    def _make_wrapped(self):
        """A fresh wrapped ``FrankaKitchen-v1`` with this env's tasks and rendering settings."""
        return _wrapped_class()(
            tasks_to_complete=list(self.tasks),
            terminate_on_tasks_completed=False,
            render_mode=self.render_mode,
            width=self.width,
            height=self.height,
        )

    def _validate_action(self, action: Any) -> list[float]:
        """``action`` as 9 floats, or ``ValueError`` before the simulator is touched."""
        return validated_action(action, self.action_space, "KitchenEnv")

    def _velocity_command(self, target: Any) -> np.ndarray:
        """The wrapped env's action that sets the servos to ``target`` (clipped to the joint
        limits), as far as one step reaches from the observed posture it adds commands to."""
        target = np.clip(target, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        return np.clip((target - self._robot._last_robot_qpos) / self._reach, -1.0, 1.0)

    def _get_info(self) -> dict[str, Any]:
        order = tuple(self._order)
        return {
            "is_success": len(order) >= self.success_tasks,
            "mode": order[0] if order else -1,
            "tasks_completed": [TASKS[i] for i in order],
            "completion_order": order,
        }

    # -- copying and pickling ---------------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        # The wrapped env (EzPickle) would come back freshly constructed; keep its full state.
        k, r = self._kitchen, self._robot
        state = {key: v for key, v in self.__dict__.items() if key not in ("_kitchen", "_robot")}
        state["_sim"] = {
            "physics": _physics_state(k.model, k.data),
            "robot_rng": r.np_random.bit_generator.state if r._np_random is not None else None,
            "last_robot_qpos": getattr(r, "_last_robot_qpos", None),
            "tasks_to_complete": set(k.tasks_to_complete),
            "episode_task_completions": list(k.episode_task_completions),
        }
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        sim = state.pop("_sim")
        self.__dict__.update(state)
        self._kitchen = self._make_wrapped()
        self._robot = k = self._kitchen.robot_env
        k.init_qpos = self._init_qpos.copy()
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(k.model, k.data, sim["physics"], spec)
        mujoco.mj_forward(k.model, k.data)
        if sim["robot_rng"] is not None:
            k.np_random = np.random.default_rng()
            k.np_random.bit_generator.state = sim["robot_rng"]
        if sim["last_robot_qpos"] is not None:
            k._last_robot_qpos = np.array(sim["last_robot_qpos"])
        self._kitchen.tasks_to_complete = set(sim["tasks_to_complete"])
        self._kitchen.episode_task_completions[:] = sim["episode_task_completions"]


class KitchenV1Env(KitchenEnv):
    """``vfp/Kitchen-v1``: :class:`KitchenEnv` acting in absolute joint positions by default
    (``action_type="joint_position"``), its demos recorded with DART noise on the arm targets
    (see :class:`KitchenEnv`, Version history)."""

    task_spec = TaskSpec(
        expert="demos.experts.kitchen:KitchenV1Expert",
        dataset_name="kitchen",
        demo_env_kwargs={"action_type": "joint_position", "action_noise": DART_NOISE},
        protocol="kitchen",
        vectorization_mode="async",  # a ~2 ms step: workers pay (docs/scaling.md)
    )

    def __init__(self, *args: Any, action_type: str = "joint_position", **kwargs: Any) -> None:
        super().__init__(*args, action_type=action_type, **kwargs)


class KitchenV2Env(KitchenV1Env):
    """``vfp/Kitchen-v2``: :class:`KitchenV1Env` (the same observations, actions, dynamics and
    success), demonstrated by an expert that follows 14 fixed task sequences (see
    :class:`KitchenEnv`, Version history)."""

    task_spec = dataclasses.replace(
        KitchenV1Env.task_spec,
        expert="demos.experts.kitchen:KitchenV2Expert",
        protocol="kitchen-long",
    )


def _physics_state(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


__all__ = [
    "ACTION_TYPES",
    "DART_NOISE",
    "JOINT_LIMITS",
    "KitchenEnv",
    "KitchenV1Env",
    "KitchenV2Env",
    "OBS_TYPES",
    "SUCCESS_TASKS",
    "TASK_SITES",
    "TASKS",
    "check_action_type",
    "check_obs_type",
    "kitchen_model_path",
]
