"""What a multi-modal task declares to the rest of the suite.

Every ``vfp/*`` environment is a :class:`MultiModalTask`: besides the Gymnasium API it names its
behaviour modes, answers the optional questions the evaluator and the plots ask
(:meth:`~MultiModalTask.map_geometry`, :meth:`~MultiModalTask.decision_point`,
:meth:`~MultiModalTask.observation_clearance`) and carries a :class:`TaskSpec` with its defaults
for the suite: which scripted expert demonstrates it, how its demos are recorded, how many
actions every method executes per plan, how it is evaluated. ``demos`` and ``evaluation`` ask the
task through :func:`task_spec` / :func:`task_class`; they hold no tables keyed by env ids.

Adding a task is one env module (a class with a ``task_spec``), one expert module (a
``demos.ScriptedExpert`` subclass) and one :func:`register_task` line; a task in a user's own
package is named as ``gym.make`` names it, ``"mypkg:mypkg/Line-v0"``.
"""

from __future__ import annotations

import atexit
import importlib
import re
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import load_env_creator, parse_env_id

__all__ = [
    "MultiModalTask",
    "TaskSpec",
    "register_task",
    "resolve_env",
    "task_class",
    "task_of",
    "task_spec",
]


@dataclass(frozen=True)
class TaskSpec:
    """A task's defaults for the suite; every field has the value a plain Gymnasium env gets.

    Args:
        expert: ``"module:Class"`` of the task's scripted expert (a ``demos.ScriptedExpert``);
            None when the task has none (``vfp demos generate`` then refuses it).
        dataset_name: the ``<name>`` of its default dataset ``<ns>/<name>/scripted-vN``, a format
            string filled from the env's keyword arguments over ``dataset_name_defaults`` (e.g.
            ``"sorting-{num_boxes}"``); None derives it from the id (``CupsNesting`` ->
            ``cups-nesting``). The namespace ``<ns>`` and the version ``N`` are the env's.
        dataset_name_defaults: values of the env arguments ``dataset_name`` names, when not given.
        demo_env_kwargs: env arguments demonstrations are recorded with unless given otherwise
            (e.g. DART perturbations ``action_noise``); evaluation never uses them.
        n_action_steps: actions executed per plan by EVERY method on this task (a comparison
            never gives one method more closed-loop control than another); None keeps each
            policy's own default.
        rollouts_per_context: rollouts per start context in ``vfp compare`` (> 1 reports D3IL's
            context-conditional entropy; 1 for tasks with a fixed start).
        protocol: the training budget ``vfp compare`` uses when none is given
            (a name in ``policies.PROTOCOLS``).
        vectorization_mode: how the evaluator steps its envs, ``"sync"`` (one process) or
            ``"async"`` (one subprocess per env), chosen per task by measurement: a light
            env loses more to inter-process traffic than the parallel steps gain.
        policy_config: config fields this task sets for one method, by policy name (e.g.
            ``{"vfp": {"prediction": "velocity"}}``): a method's setting measured to suit the
            task (its results page says on what). Applied over ``n_action_steps``; explicit
            overrides (``vfp train --set``) take precedence.
    """

    expert: str | None = None
    dataset_name: str | None = None
    dataset_name_defaults: Mapping[str, Any] = field(default_factory=dict)
    demo_env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    n_action_steps: int | None = None
    rollouts_per_context: int = 1
    protocol: str = "standard"  # policies.protocols.DEFAULT_PROTOCOL (no torch import here)
    vectorization_mode: str = "sync"
    policy_config: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Own copies: a spec is shared by every instance of its task.
        object.__setattr__(self, "dataset_name_defaults", dict(self.dataset_name_defaults))
        object.__setattr__(self, "demo_env_kwargs", dict(self.demo_env_kwargs))
        for name, fields in self.policy_config.items():
            if not isinstance(fields, Mapping):
                raise ValueError(
                    f"policy_config[{name!r}]={fields!r}; expected a mapping of config fields"
                )
        object.__setattr__(
            self, "policy_config", {k: dict(v) for k, v in self.policy_config.items()}
        )
        if self.expert is not None and ":" not in self.expert:
            raise ValueError(f"expert={self.expert!r}; expected a 'module:Class' entry point")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"n_action_steps={self.n_action_steps!r}; expected an int >= 1")
        if self.rollouts_per_context < 1:
            raise ValueError(f"rollouts_per_context={self.rollouts_per_context!r}; expected >= 1")
        if self.vectorization_mode not in ("sync", "async"):
            raise ValueError(
                f"vectorization_mode={self.vectorization_mode!r}; expected 'sync' or 'async'"
            )

    def dataset_id(self, env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> str:
        """The default dataset of ``env_id`` made with ``env_kwargs``:
        ``vfp/Avoiding-v0`` -> ``vfp/avoiding/scripted-v0``, ``mypkg:ext/Line-v1`` ->
        ``ext/line/scripted-v1`` (the env's namespace, ``vfp`` when it has none)."""
        namespace, base, version = parse_env_id(env_id.rpartition(":")[2])
        if self.dataset_name is None:
            name = re.sub(r"(?<=[a-z])(?=[A-Z])", "-", base).lower()
        else:
            name = self.dataset_name.format(**{**self.dataset_name_defaults, **(env_kwargs or {})})
        return f"{namespace or 'vfp'}/{name}/scripted-v{version or 0}"

    def demo_kwargs(self, env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The env arguments demos are recorded with: ``demo_env_kwargs`` under ``env_kwargs``."""
        return {**self.demo_env_kwargs, **(env_kwargs or {})}

    def policy_overrides(self, policy: str | None = None) -> dict[str, Any]:
        """Policy config fields this task sets: ``n_action_steps`` for every method, and with
        ``policy`` (a policy name) that method's ``policy_config`` over it."""
        fields = {} if self.n_action_steps is None else {"n_action_steps": self.n_action_steps}
        return {**fields, **self.policy_config.get(policy, {})}


class MultiModalTask:
    """Mixin that every ``vfp/*`` environment inherits: the task's declared knowledge.

    Class attributes: ``num_modes`` / ``mode_names`` (the behaviour modes ``info["mode"]``
    labels), ``modes_need_success`` (whether a rollout's mode counts only when it succeeds;
    Kitchen's mode, the first task, counts either way), ``return_label`` (what an episode's
    summed reward counts, e.g. ``"tasks / episode"``; None when the return is not reported),
    ``return_levels`` (when the return counts sub-tasks, the most that count: evaluations then
    report the share of episodes whose return reaches 1, 2, ... of them, Diffusion Policy's
    Kitchen p1-p4; 0: not reported) and ``task_spec``. The hook methods return None when a task
    does not answer them.
    """

    num_modes: int = 0
    mode_names: tuple[str, ...] = ()
    modes_need_success: bool = True
    return_label: str | None = None
    return_levels: int = 0
    task_spec: ClassVar[TaskSpec] = TaskSpec()

    def close_at_exit(self) -> None:
        """Have :meth:`close` run at interpreter exit if the env is still open then: a GL context
        (``mujoco.Renderer``) freed only by the garbage collector at shutdown raises, as its
        libraries are gone by then. Envs call this right after creating a renderer."""
        global _EXIT_HOOKED
        _OPEN_RENDERING.add(self)
        if not _EXIT_HOOKED:
            # Registered after MuJoCo's own exit hook (eglTerminate, at the first GL context):
            # exit hooks run last-in first-out, so the envs close while EGL is still up.
            atexit.register(_close_rendering_envs)
            _EXIT_HOOKED = True

    def map_geometry(self) -> dict[str, Any] | None:
        """A planar task's map for trajectory plots, None for tasks not drawn on one. Keys:
        ``xy_slice`` (the observation's ``(start, stop)`` of the drawn xy), ``xlim``, ``ylim``,
        and optionally ``circles`` / ``targets`` (``(x, y, r)`` lists), ``zones``
        (``(((x0, x1), (y0, y1)), colour)`` list), ``finish_y``, ``start`` (xy), ``box_slices`` /
        ``box_colours`` (observation slices of objects drawn along the path, and their colours)."""
        return None

    def decision_point(self, observation: np.ndarray, mode: int) -> tuple[int, int] | None:
        """``(index, choice)`` of the mode decision ``observation`` is at, for per-decision
        diagnostics; None when the task has no named decision points or none is near."""
        return None

    def observation_clearance(self, observations: np.ndarray) -> float | None:
        """Smallest distance to an obstacle over ``observations`` ``[T, obs_dim]`` (metres); None
        for tasks without obstacles."""
        return None


#: Envs holding a GL context, closed at exit (weak: a collected env closes its own renderer).
_OPEN_RENDERING: weakref.WeakSet = weakref.WeakSet()
_EXIT_HOOKED = False


def _close_rendering_envs() -> None:
    for env in list(_OPEN_RENDERING):
        try:
            env.close()
        except Exception:  # noqa: BLE001 - the interpreter is exiting; close the others
            pass


def register_task(env_id: str, entry_point: str, max_episode_steps: int | None = None) -> None:
    """Register a task with Gymnasium (string entry point, so async vector envs and Minari's
    ``recover_environment`` can rebuild it); a second call for the same id does nothing."""
    if not isinstance(entry_point, str) or ":" not in entry_point:
        raise ValueError(f"entry_point={entry_point!r}; expected a 'module:Class' string")
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps)


def resolve_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None) -> tuple[str, dict]:
    """``(registered id, env kwargs)`` for an id as users write it: ``"mypkg:mypkg/Line-v0"``
    imports ``mypkg`` (which registers the task) and becomes ``mypkg/Line-v0``, so datasets and
    results name the task itself; ``Meta-World/MT1`` with ``env_name`` becomes
    ``vfp/MetaWorld-v0``. An id not yet registered is looked up in Gymnasium-Robotics (Adroit,
    Fetch, the mazes: the envs of Minari's D4RL datasets), so ``AdroitHandPen-v1`` works as
    written. Any other id is returned as it is."""
    from vfp_envs.metaworld import resolve_env as resolve_metaworld

    module, _, name = env_id.rpartition(":")
    if module:  # as gym.make reads it
        importlib.import_module(module)
    _register_env_packages(name)
    return resolve_metaworld(name, dict(env_kwargs or {}))


#: Packages whose env ids users write without a module prefix; imported (which registers their
#: envs) only when an id is not registered yet.
ENV_PACKAGES = ("gymnasium_robotics",)


def _register_env_packages(name: str) -> None:
    for package in ENV_PACKAGES:
        if name in gym.registry:
            return
        try:
            gym.register_envs(importlib.import_module(package))
        except ImportError:
            continue


def _registered_spec(env_id: str) -> gym.envs.registration.EnvSpec:
    name, _ = resolve_env(env_id) if ":" in env_id else (env_id, None)
    _register_env_packages(name)
    if name not in gym.registry:
        vfp_ids = sorted(i for i in gym.registry if i.startswith("vfp/"))
        raise ValueError(
            f"unknown env id {env_id!r}; registered vfp ids: {vfp_ids} (or any Gymnasium id); "
            "a task of your own package is named 'module:Id-v0' (it registers on import)"
        )
    return gym.registry[name]


def task_class(env_id: str) -> type:
    """The class (or factory) registered for ``env_id``, without building an env."""
    entry = _registered_spec(env_id).entry_point
    return load_env_creator(entry) if isinstance(entry, str) else entry


def task_spec(env_id: str) -> TaskSpec:
    """The :class:`TaskSpec` of ``env_id`` (a default one for envs that declare none)."""
    cls = task_class(env_id)
    return (
        cls.task_spec if isinstance(cls, type) and issubclass(cls, MultiModalTask) else TaskSpec()
    )


def task_of(env: gym.Env) -> MultiModalTask:
    """What ``env`` declares as a task: its unwrapped env when that is a :class:`MultiModalTask`,
    else a plain one (no modes, every hook None), so generic code asks every env the same way."""
    unwrapped = env.unwrapped
    return unwrapped if isinstance(unwrapped, MultiModalTask) else MultiModalTask()
