"""``vfp/MetaWorld-v0``: one Meta-World (v3) task with its goal observed, as DP3 and FlowPolicy
evaluate it; and the paper's Meta-World task groups (Table I: Easy / Medium / Hard / Very Hard).

Meta-World's own id ``Meta-World/MT1`` (``env_name=<task>``) is accepted wherever an env id is
(:func:`resolve_env`) and means this env.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from vfp_envs.base import check_render_mode, validated_action
from vfp_envs.task import MultiModalTask, TaskSpec

#: Meta-World's own single-task id; resolved to :data:`ENV_ID` with the same ``env_name``.
METAWORLD_MT1_ID = "Meta-World/MT1"
#: Our id: a Meta-World task as DP3 / FlowPolicy run it (goal observed, fresh goal per reset,
#: 200 steps, the episode ends at success).
ENV_ID = "vfp/MetaWorld-v0"
#: DP3 and FlowPolicy run every Meta-World episode for 200 steps (``episode_length = 200`` in
#: their ``MetaWorldEnv``), not Meta-World's own 500.
MAX_EPISODE_STEPS = 200
OBS_DIM = 39
ACTION_DIM = 4

#: The paper's Meta-World groups (VFP Table I: Easy 21 / Medium 4 / Hard 4 / Very Hard 5 = 34
#: tasks). Source: the 34 ``metaworld_<task>.yaml`` task configs of FlowPolicy (Zhang et al.
#: 2025, github.com/zql-kk/FlowPolicy, ``flow_policy_3d/config/task``), the Meta-World tasks of
#: FlowPolicy's and VFP's tables, split by the difficulty grouping of DP3 (Ze et al. 2024,
#: following Seo et al. 2022: Easy 28 / Medium 11 / Hard 6 / Very Hard 5 over all 50 tasks).
#: Of DP3's groups FlowPolicy leaves out Easy: button-press-topdown(-wall), coffee-button,
#: door-lock, drawer-open, handle-press-side, handle-pull-side; Medium: basketball,
#: bin-picking, box-close, coffee-push, push-wall, sweep, sweep-into; Hard: pick-out-of-hole,
#: push-back.
TASK_GROUPS: dict[str, tuple[str, ...]] = {
    "easy": (
        "button-press", "button-press-wall", "dial-turn", "door-close", "door-open",
        "door-unlock", "drawer-close", "faucet-close", "faucet-open", "handle-press",
        "handle-pull", "lever-pull", "peg-unplug-side", "plate-slide", "plate-slide-back",
        "plate-slide-back-side", "plate-slide-side", "reach", "reach-wall", "window-close",
        "window-open",
    ),
    "medium": ("coffee-pull", "hammer", "peg-insert-side", "soccer"),
    "hard": ("assembly", "hand-insert", "pick-place", "push"),
    "very-hard": ("disassemble", "pick-place-wall", "shelf-place", "stick-pull", "stick-push"),
}  # fmt: skip


def task_names() -> tuple[str, ...]:
    """Every Meta-World v3 task installed, without the ``-v3`` suffix (50 in metaworld 3.1)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return tuple(sorted(name.removesuffix("-v3") for name in ALL_V3_ENVIRONMENTS))


def canonical_task(env_name: Any) -> str:
    """``"hammer"``, ``"hammer-v3"`` or ``"hammer-v3-goal-observable"`` -> ``"hammer"``;
    ``ValueError`` listing the valid names for anything else."""
    valid = task_names()
    name = str(env_name).removesuffix("-goal-observable").removesuffix("-v3")
    if name not in valid:
        raise ValueError(
            f"unknown Meta-World task env_name={env_name!r}; expected one of {', '.join(valid)} "
            "(with or without the -v3 suffix)"
        )
    return name


def resolve_env(env_id: str, env_kwargs: dict[str, Any] | None = None) -> tuple[str, dict]:
    """Map Meta-World's ``Meta-World/MT1`` (``env_name=<task>``) to ``vfp/MetaWorld-v0`` with
    the canonical task name; any other id is returned unchanged. ``ValueError`` for a missing
    or unknown task, or for MT1 arguments this env does not take."""
    kwargs = dict(env_kwargs or {})
    if env_id not in (METAWORLD_MT1_ID, ENV_ID):
        return env_id, kwargs
    if "env_name" not in kwargs:
        raise ValueError(
            f"{env_id} needs the task: pass --env-kwargs env_name=<task> (env_kwargs="
            f"{{'env_name': ...}}), one of {', '.join(task_names())}"
        )
    allowed = {"env_name", "render_mode", "width", "height", "camera_name"}
    if env_id == METAWORLD_MT1_ID:
        extra = sorted(set(kwargs) - allowed)
        if extra:
            raise ValueError(
                f"{env_id} arguments {extra} are not supported here; {ENV_ID} takes "
                f"{sorted(allowed)} (200-step episodes that end at success, a fresh goal per "
                "seeded reset)"
            )
    kwargs["env_name"] = canonical_task(kwargs["env_name"])
    return ENV_ID, kwargs


class MetaWorldEnv(MultiModalTask, gym.Env):
    """One Meta-World v3 task (Sawyer arm), goal observed, fresh object and goal positions at
    every seeded reset - the setting of DP3 and FlowPolicy (and so of VFP's Table I).

    ## Description
    A thin wrapper of Meta-World's ``<task>-v3-goal-observable`` env (imported, not copied).
    As DP3's and FlowPolicy's ``MetaWorldEnv`` do, the random start vector is not frozen:
    every reset draws new object / goal positions - here from the env's ``np_random``, so
    ``reset(seed=s)`` gives the same start for the same ``s``. Dataset ids:
    ``vfp/metaworld-<task>/scripted-v0``.

    ## Action space
    `Box(-1, 1, (4,), float32)`, Meta-World's: end-effector displacement x, y, z (scaled by
    1/100 m per step) and gripper effort (+1 closes). Values outside the range are clipped; a
    wrong shape or a NaN/inf raises ``ValueError`` and leaves the simulator untouched.

    ## Observation space
    `Box(-inf, inf, (39,), float32)`, Meta-World's state: hand position (0-2), gripper
    opening (3), first object position and quaternion (4-10), second object position and
    quaternion (11-17, zeros in one-object tasks), the same 18 values of the previous step
    (18-35), goal position (36-38).

    ## Rewards and success
    Meta-World's dense reward (0-10 per step). ``info["is_success"]`` is Meta-World's
    ``info["success"]``; the episode *terminates* at the first successful step - DP3 and
    FlowPolicy count an episode as a success if any step succeeded, which is the same metric
    - and is truncated after 200 steps (``max_episode_steps``, DP3's and FlowPolicy's
    episode length; Meta-World's own is 500).

    ## Modes
    None: a Meta-World task has one scripted behaviour with no discrete choice that would
    label a mode, so ``info["mode"]`` is always -1, ``num_modes`` 0 and the behaviour entropy
    is not reported.

    ## Arguments
    - ``env_name`` (required): the task, e.g. ``"hammer"`` (``"hammer-v3"`` also accepted);
      a missing or unknown name raises ``ValueError`` listing the 50 valid ones. Groups:
      :data:`TASK_GROUPS`.
    - ``render_mode``: ``None`` or ``"rgb_array"``; ``width``, ``height``, ``camera_name``
      (Meta-World's cameras, default ``"corner2"``, DP3's).

    ## Version history
    - v0: initial release.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 80}
    num_modes = 0
    task_spec = TaskSpec(
        expert="demos.experts.metaworld:MetaWorldExpert",
        dataset_name="metaworld-{env_name}",
        protocol="metaworld",
        # Velocity experts and the E step from each window's own noise draw: VFP's Meta-World
        # settings, measured on the Medium, Hard and Very Hard groups
        # (docs/results/metaworld.md); Avoiding's clean-chunk experts cost these precise,
        # single-mode tasks.
        policy_config={"vfp": {"prediction": "velocity", "e_step": "draw_at_zero"}},
    )
    mode_names: tuple[str, ...] = ()

    def __init__(
        self,
        env_name: str | None = None,
        render_mode: str | None = None,
        width: int = 480,
        height: int = 480,
        camera_name: str = "corner2",
    ) -> None:
        check_render_mode(render_mode, self.metadata["render_modes"])
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        if env_name is None:
            raise ValueError(f"{ENV_ID} needs env_name=<task>, one of {', '.join(task_names())}")
        self.env_name = canonical_task(env_name)
        cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.env_name}-v3-goal-observable"]
        self._mw = cls(render_mode=render_mode)
        renderer = self._mw.mujoco_renderer  # its viewer is created on the first render()
        renderer.width, renderer.height = width, height
        renderer.camera_id = mujoco.mj_name2id(
            self._mw.model, mujoco.mjtObj.mjOBJ_CAMERA, camera_name
        )
        if renderer.camera_id < 0:
            raise ValueError(f"camera_name={camera_name!r} is not a camera of {self.env_name}")
        # DP3 / FlowPolicy: a fresh start vector at every reset, here drawn from np_random.
        self._mw._freeze_rand_vec = False
        self._mw.seeded_rand_vec = True
        self._mw.max_path_length = 1 << 30  # the TimeLimit (200 steps) truncates, not Meta-World
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": int(self._mw.metadata["render_fps"])}
        self.observation_space = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; this env takes none")
        # Meta-World ignores reset(seed=...); its generator is set through seed(). Drawing the
        # inner seed from our np_random keeps seedless resets deterministic after a seed.
        self._mw.seed(int(self.np_random.integers(2**31)))
        obs, _ = self._mw.reset()
        return obs.astype(np.float32), {"is_success": False, "mode": -1}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = self._validate_action(action)
        obs, reward, _, _, info = self._mw.step(np.clip(a, -1.0, 1.0).astype(np.float32))
        success = bool(info["success"])
        info = {**info, "is_success": success, "mode": -1}
        return obs.astype(np.float32), float(reward), success, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        frame = self._mw.render()
        self.close_at_exit()
        return frame

    def close(self) -> None:
        self._mw.close()

    def _validate_action(self, action: Any) -> list[float]:
        return validated_action(action, self.action_space, f"MetaWorldEnv {self.env_name}")


__all__ = [
    "ENV_ID",
    "MAX_EPISODE_STEPS",
    "METAWORLD_MT1_ID",
    "MetaWorldEnv",
    "TASK_GROUPS",
    "canonical_task",
    "resolve_env",
    "task_names",
]
