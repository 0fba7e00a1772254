"""``vfp probe``: where a policy's long-horizon rollouts fail.

Two measurements, for tasks whose return counts sub-tasks done (Kitchen: tasks per episode):

- **Hand-over probes**: the task's scripted expert acts until the episode's return reaches
  ``k``, then the policy takes over from the expert's state (its observation history and queued
  actions start afresh there, as at an episode start). ``k = 0`` is the policy alone. If the
  policy completes the remaining sub-tasks after a hand-over but not from the start, what
  fails is what comes first (the first choice, the first task); if it fails the same way from
  every ``k``, the failure is in the sub-tasks themselves.
- **Failure phases** of every episode that ends without success, read from the simulator
  for envs that expose ``task_distances()`` and ``hand_to_sites()`` (Kitchen). The episode's
  *target* is the remaining task whose site the hand stayed nearest to over its last
  ``DWELL_STEPS`` steps (median distance): what the policy was busy with when time ran out.
  Its phase: *contact* - the target's object moved towards its goal but did not get there;
  *reached* - the hand came within ``REACH_M`` of the target's site without moving its
  object; *transit* - neither, split into *stalled* (the hand moved less than ``STALL_M`` over
  the last ``STALL_STEPS`` steps) and *wandering*. Objects of other remaining tasks that moved
  are counted apart as *bumped*: the hand brushes a lever on its way elsewhere (the light
  switch beside the burners and the slide cabinet), which is not an attempt.
- **Off-support distance**: each policy state's distance to the nearest demonstrated state
  (normalised observations, a KD-tree over the dataset) against the same distance for the
  demos' own states measured to *other* episodes; a policy that has left the demos' support
  reads several times the demos' own value.
"""

from __future__ import annotations

from collections import Counter, defaultdict, deque
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

#: A task's object counts as moved when its goal distance fell by this much (joint units).
MOVED = 0.05
#: The hand "reached" a task when it came this close to the task's site (m).
REACH_M = 0.06
#: Stalled: the hand moved less than STALL_M (m) over the last STALL_STEPS steps.
STALL_M = 0.02
STALL_STEPS = 50
#: The target is the remaining task whose site the hand was nearest over this many last steps.
DWELL_STEPS = 200
#: The failure phases, in the order reports list them.
PHASES = ("contact", "reached", "transit (stalled)", "transit (wandering)")


def _phase(
    start: dict[str, float],
    end: dict[str, float],
    closest: dict[str, float],
    dwell: dict[str, float],
    moved_m: float | None,
) -> tuple[str, str | None, list[str]]:
    """``(phase, target task, bumped tasks)`` of one failed episode (see the module
    docstring): ``start`` / ``end`` are the remaining tasks' goal distances at the hand-over
    and at the end, ``closest`` the hand's nearest approach to each remaining site, ``dwell``
    its median distance to each over the last ``DWELL_STEPS`` steps."""
    moved = {t for t in end if start[t] - end[t] > MOVED}
    target = min(dwell, key=dwell.get) if dwell else None
    bumped = sorted(moved - {target})
    if target in moved:
        return "contact", target, bumped
    if target is not None and closest.get(target, np.inf) < REACH_M:
        return "reached", target, bumped
    if moved_m is not None and moved_m < STALL_M:
        return "transit (stalled)", target, bumped
    return "transit (wandering)", target, bumped


def _support_index(dataset_id: str, normalize):
    """KD-tree over a dataset's normalised states, and each demo state's nearest distance to a
    state of another episode (the demos' own spread, the reference for off-support distances)."""
    import minari
    from scipy.spatial import cKDTree

    episodes = [ep.observations[:-1] for ep in minari.load_dataset(dataset_id).iterate_episodes()]
    states = normalize(np.concatenate(episodes))
    owner = np.concatenate([np.full(len(e), i) for i, e in enumerate(episodes)])
    tree = cKDTree(states)
    rng = np.random.default_rng(0)
    sample = rng.choice(len(states), size=min(2000, len(states)), replace=False)
    dist, idx = tree.query(states[sample], k=64)
    other = owner[idx] != owner[sample][:, None]
    own = np.where(other.any(1), np.where(other, dist, np.inf).min(1), np.nan)
    return tree, float(np.nanmedian(own))


def probe(
    policy: Any,
    env_id: str,
    handovers: tuple[int, ...] = (0, 1, 2, 3),
    n_episodes: int = 50,
    seed: int = 10_000,
    env_kwargs: dict[str, Any] | None = None,
    dataset_id: str | None = None,
    progress: bool = True,
    max_episode_steps: int | None = None,
) -> dict[str, Any]:
    """Hand-over probes and failure phases of ``policy`` (a Policy or a checkpoint directory)
    on ``env_id``; with ``dataset_id``, off-support distances too. Episode ``j`` of every
    hand-over level starts from ``reset(seed=seed + j)`` with the expert's draws seeded from
    ``seed + j``, so the levels share their starts and the expert's task orders.
    ``max_episode_steps`` replaces the env's time limit (a policy that is slow rather than
    stuck completes more tasks with a longer one). Returns
    ``{"levels": [{"handover", "episodes", "tasks_per_episode", "policy_tasks_per_episode",
    "success", "expert_failed", "phases", "phase_tasks", "target_dwell_m", "bumped",
    "off_support"}, ...], "demo_support": float | None}``: ``phase_tasks`` counts
    "phase: target task", ``target_dwell_m`` the median over those episodes of the hand's
    dwell distance to the target (m), ``bumped`` the other remaining tasks' moved objects."""
    import torch

    import demos
    import vfp_envs
    from evaluation.evaluate import _resolve
    from policies.controller import ActionChunkController

    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    policy, _ = _resolve(policy)
    norm = policy.normalizer

    def normalize(x: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return norm.normalize_obs(torch.as_tensor(x, dtype=torch.float32)).numpy()

    tree, demo_support = (None, None)
    if dataset_id is not None:
        tree, demo_support = _support_index(dataset_id, normalize)
    limit = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    env = gym.make(env_id, **limit, **env_kwargs)
    raw = env.unwrapped
    phases_known = hasattr(raw, "task_distances") and hasattr(raw, "hand_to_sites")
    controller = ActionChunkController(policy, num_envs=1, seed=seed)
    levels = []
    for k in handovers:
        returns, own, successes, phases, tasks, support = [], [], [], Counter(), Counter(), []
        bumped, dwell_m = Counter(), defaultdict(list)
        expert_failed = 0
        bar = tqdm(range(n_episodes), desc=f"probe handover {k}", disable=not progress)
        for j in bar:
            obs, _ = env.reset(seed=seed + j)
            expert = demos.make_expert(env_id, env_kwargs)
            expert.reset(obs, np.random.default_rng(seed + j), None)
            ret, info, acting = 0.0, {}, k == 0
            at_switch = 0.0 if acting else None
            start = closest = hands = recent = None
            visited: list[np.ndarray] = []
            controller.reset()
            while True:
                if not acting and ret >= k:
                    acting, at_switch = True, ret
                    controller.reset()
                if acting and phases_known and start is None:
                    start, closest, hands, recent = (
                        raw.task_distances(),
                        {},
                        [],
                        deque(maxlen=DWELL_STEPS),
                    )
                action = controller.act(obs) if acting else expert.act(obs)
                obs, reward, terminated, truncated, info = env.step(action)
                ret += float(reward)
                if acting and phases_known:
                    done = set(info.get("tasks_completed", ()))
                    sites = {t: d for t, d in raw.hand_to_sites().items() if t not in done}
                    for t, d in sites.items():
                        closest[t] = min(closest.get(t, np.inf), d)
                    recent.append(sites)
                    hands.append(raw.data.site("end_effector").xpos.copy())
                if acting and tree is not None:
                    visited.append(obs)
                if terminated or truncated:
                    break
            if visited:
                support.extend(tree.query(normalize(np.stack(visited)))[0])
            success = bool(info.get("is_success", False))
            returns.append(ret)
            own.append(0.0 if at_switch is None else ret - at_switch)
            expert_failed += at_switch is None
            successes.append(success)
            if not success and phases_known and start is not None:
                done = set(info.get("tasks_completed", ()))
                end = {t: d for t, d in raw.task_distances().items() if t not in done}
                start_left = {t: start[t] for t in end}
                moved = None
                if len(hands) >= STALL_STEPS:
                    moved = float(np.linalg.norm(hands[-1] - hands[-STALL_STEPS]))
                near = {t: closest[t] for t in end if t in closest}
                dwell = {t: float(np.median([r[t] for r in recent if t in r])) for t in end}
                phase, task, others = _phase(start_left, end, near, dwell, moved)
                phases[phase] += 1
                if task is not None:
                    tasks[f"{phase}: {task}"] += 1
                    dwell_m[task].append(dwell[task])
                bumped.update(others)
        levels.append(
            {
                "handover": k,
                "episodes": n_episodes,
                "tasks_per_episode": float(np.mean(returns)),
                "policy_tasks_per_episode": float(np.mean(own)),
                "success": float(np.mean(successes)),
                "expert_failed": expert_failed,
                "phases": dict(phases),
                "phase_tasks": dict(tasks.most_common()),
                "target_dwell_m": {t: float(np.median(d)) for t, d in sorted(dwell_m.items())},
                "bumped": dict(bumped.most_common()),
                "off_support": None if not support else float(np.median(support)),
            }
        )
    env.close()
    return {
        "env_id": env_id,
        "seed": seed,
        "max_episode_steps": env.spec.max_episode_steps,
        "levels": levels,
        "demo_support": demo_support,
    }


def format_probe(report: dict[str, Any]) -> str:
    """The probe report as a Markdown table, one row per hand-over level."""
    lines = [
        "| expert does | tasks / episode | by the policy | success | failure phases | "
        "off-support (median) |",
        "|---|---|---|---|---|---|",
    ]
    for lv in report["levels"]:
        phases = ", ".join(f"{p} {n}" for p, n in sorted(lv["phases"].items())) or "-"
        sup = "-" if lv["off_support"] is None else f"{lv['off_support']:.3f}"
        lines.append(
            f"| {lv['handover']} | {lv['tasks_per_episode']:.2f} | "
            f"{lv['policy_tasks_per_episode']:.2f} | {lv['success']:.2f} | {phases} | {sup} |"
        )
    if report.get("demo_support") is not None:
        lines.append(
            f"\nDemos' own nearest-other-episode distance (median): {report['demo_support']:.3f}"
        )
    for lv in report["levels"]:
        if lv["phase_tasks"]:
            top = ", ".join(f"{t} {n}" for t, n in lv["phase_tasks"].items())
            dwell = lv.get("target_dwell_m") or {}
            where = ", ".join(f"{t} {1000 * d:.0f} mm" for t, d in dwell.items())
            bumped = ", ".join(f"{t} {n}" for t, n in (lv.get("bumped") or {}).items())
            lines.append(
                f"- expert does {lv['handover']}: {top}; hand's median distance to the target "
                f"at the end: {where or '-'}; bumped: {bumped or 'none'}"
            )
    return "\n".join(lines)


__all__ = ["PHASES", "format_probe", "probe"]
