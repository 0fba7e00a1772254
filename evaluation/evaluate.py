"""The shared evaluator: rollouts in a vector env, on fixed seeds shared by every policy."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import vfp_envs  # registers the vfp/ ids
from evaluation.metrics import behaviour_entropy, conditional_behaviour_entropy, wilson_interval


def check_int(name: str, value: Any, minimum: int, alternative: str = "") -> None:
    """``ValueError`` naming ``name`` and its value unless ``value`` is an int (not a bool) of at
    least ``minimum``; ``alternative`` names what else is accepted (e.g. ``" or None"``)."""
    if isinstance(value, bool) or int(value) != value or value < minimum:
        raise ValueError(f"{name}={value!r}; expected an int >= {minimum}{alternative}")


class Agent(Protocol):
    """What the evaluator drives: a batched, stateful actor over ``num_envs`` envs."""

    def reset(self, mask: np.ndarray | None = None) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass
class EvalResult:
    """Evaluation of one policy (or the mean over several training seeds) on one env.

    Field names are the public API and the keys of ``results.json``. ``entropy``
    and ``mode_counts`` are over the modes of successful episodes, or, for envs whose class
    sets ``modes_need_success = False`` (Kitchen: the first task), of every episode whose mode
    was determined.
    """

    env_id: str
    policy: str
    n_episodes: int
    seed: int
    success_rate: float
    success_ci: tuple[float, float]
    reward_mean: float
    entropy: float | None
    entropy_conditional: float | None
    mode_counts: list[int]
    undetermined_successes: int
    episode_length_mean: float
    latency_ms_median: float | None
    latency_ms_p95: float | None
    nfe: int | None
    prior_nfe: int | None
    active_parameters: int | None
    wall_time_s: float
    num_envs: int
    errors: list[str] = field(default_factory=list)
    success_std: float | None = None
    entropy_std: float | None = None
    per_seed: list[dict[str, Any]] = field(default_factory=list)
    return_shares: list[float] | None = None
    """For tasks with ``return_levels`` n: the shares of episodes whose return reached 1..n
    (Kitchen: p1-p4, at least 1, 2, 3, 4 tasks completed); None otherwise."""
    episode_returns: list[float] = field(default_factory=list)
    success_steps: int | None = None
    """None: an episode succeeds when the env's flag is on at its last step; N: on at least N
    of its steps (:func:`evaluate`)."""
    # Not serialised: per-episode data for plots.
    episode_lengths: list[int] = field(default_factory=list, repr=False)
    episode_success: list[bool] = field(default_factory=list, repr=False)
    episode_modes: list[int] = field(default_factory=list, repr=False)
    trajectories: list[np.ndarray] = field(default_factory=list, repr=False)
    chosen_experts: list[np.ndarray] = field(default_factory=list, repr=False)

    _PLOT_ONLY = ("trajectories", "chosen_experts", "episode_success", "episode_modes")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every metric (per-episode arrays for plots left out)."""
        out = {k: v for k, v in asdict(self).items() if k not in self._PLOT_ONLY}
        out["success_ci"] = list(self.success_ci)
        return out

    def save_json(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path

    def summary(self) -> str:
        ent = "n/a" if self.entropy is None else f"{self.entropy:.3f}"
        if self.entropy_conditional is not None:
            ent += f" (context-conditional {self.entropy_conditional:.3f})"
        lat = "n/a" if self.latency_ms_median is None else f"{self.latency_ms_median:.2f} ms"
        std = "" if self.success_std is None else f" +- {self.success_std:.3f}"
        present = sum(1 for c in self.mode_counts if c > 0)
        return (
            f"{self.policy} on {self.env_id}: success {self.success_rate:.3f}{std} "
            f"(95% CI {self.success_ci[0]:.3f}-{self.success_ci[1]:.3f}, {self.n_episodes} "
            f"episodes), entropy {ent}, modes {present}/{len(self.mode_counts)}, "
            f"latency {lat}, NFE {self.nfe}, active params {self.active_parameters}, "
            f"{self.wall_time_s:.1f} s"
        )


class _ErrorGuard(gym.Wrapper):
    """Turns an exception inside ``step`` (e.g. MuJoCo instability) into a failed episode."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._last_obs = obs
        return obs, info

    def step(self, action):
        try:
            obs, reward, terminated, truncated, info = self.env.step(action)
        except Exception as err:  # noqa: BLE001 - any env failure ends only this episode
            return self._last_obs, 0.0, True, False, {"is_success": False, "error": repr(err)}
        self._last_obs = obs
        return obs, reward, terminated, truncated, info


class ExpertAgent:
    """A task's scripted expert as a batched rollout agent (``reset(mask)``, ``act(obs)``), one
    expert per env.

    Each episode's mode is ``mode``, or drawn; the draws come from one generator seeded with
    ``seed``, or with ``seed_per_episode`` from ``seed + j`` for the ``j``-th episode started
    (as ``demos.run_expert_episode`` seeds episode ``j``; the videos of ``vfp demos video``).
    """

    name = "expert"

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        seed: int = 0,
        env_kwargs: dict | None = None,
        mode: int | None = None,
        seed_per_episode: bool = False,
    ) -> None:
        import demos

        self.experts = [demos.make_expert(env_id, env_kwargs) for _ in range(num_envs)]
        self.mode = None if mode is None else self.experts[0].check_mode(mode)
        self.seed, self.seed_per_episode, self.started = seed, seed_per_episode, 0
        self.rng = np.random.default_rng(seed)
        self.pending = np.ones(num_envs, dtype=bool)

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.pending |= np.ones_like(self.pending) if mask is None else mask

    def act(self, obs: np.ndarray) -> np.ndarray:
        out = []
        for i, expert in enumerate(self.experts):
            if self.pending[i]:
                rng = self.rng
                if self.seed_per_episode:
                    rng = np.random.default_rng(self.seed + self.started)
                expert.reset(obs[i], rng, self.mode)
                self.pending[i] = False
                self.started += 1
            out.append(expert.act(obs[i]))
        return np.stack(out)


def _resolve(policy: Any):
    """A Policy object, or a checkpoint directory -> (policy, name)."""
    if isinstance(policy, str | os.PathLike):
        import policies

        path = Path(policy)
        return policies.load_policy(path), path.name
    return policy, getattr(policy, "name", type(policy).__name__)


def _check_dims(policy: Any, env: gym.vector.VectorEnv, env_id: str) -> None:
    obs_space, act_space = env.single_observation_space, env.single_action_space
    for name, space in (("observation", obs_space), ("action", act_space)):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"{env_id} has a {name} space {space}; the evaluator needs flat Box")
    cfg = getattr(policy, "config", None)
    if cfg is not None and (cfg.obs_dim, cfg.action_dim) != (
        obs_space.shape[0],
        act_space.shape[0],
    ):
        raise ValueError(
            f"the policy was trained for obs_dim={cfg.obs_dim}, action_dim={cfg.action_dim}, but "
            f"{env_id} has obs_dim={obs_space.shape[0]}, action_dim={act_space.shape[0]}: was the "
            "checkpoint trained on another env?"
        )
    trained = getattr(policy, "trained_on", None) or {}
    if "action_low" in trained:
        # Equal sizes can still mean other actions (vfp/Kitchen-v0's joint velocities and
        # v1's joint positions are both 9-D): the space the policy's actions were recorded in.
        low, high = (np.asarray(trained[k], np.float32) for k in ("action_low", "action_high"))
        if low.shape != act_space.shape or not (
            np.array_equal(low, act_space.low.astype(np.float32))
            and np.array_equal(high, act_space.high.astype(np.float32))
        ):
            kwargs = trained.get("env_kwargs")
            source = f"{trained.get('env_id')}{f' {kwargs}' if kwargs else ''}"
            raise ValueError(
                f"the policy was trained on {source} (dataset "
                f"{trained.get('dataset_id')!r}), whose actions span low={low.tolist()}, "
                f"high={high.tolist()}, but {env_id} has the action space {act_space}: its "
                "actions mean something else - was the checkpoint trained on another env "
                "(or another action_type)?"
            )


def measure_latency(policy: Any, obs: np.ndarray, warmup: int = 10, repeats: int = 100):
    """Median and p95 (ms) of ``predict_action_chunk`` at batch 1, after warm-up."""
    import torch

    n_obs = policy.config.n_obs_steps
    batch = torch.as_tensor(np.repeat(obs[None, None], n_obs, axis=1), dtype=torch.float32)
    batch = batch.to(next(policy.parameters()).device)
    times = []
    with torch.no_grad():
        for i in range(warmup + repeats):
            t0 = time.perf_counter()
            policy.predict_action_chunk(batch)
            if batch.is_cuda:
                torch.cuda.synchronize()
            if i >= warmup:
                times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 95))


def evaluate(
    policy: Any,
    env_id: str,
    n_episodes: int = 100,
    seed: int = 0,
    num_envs: int | None = None,
    env_kwargs: dict[str, Any] | None = None,
    rollouts_per_context: int = 1,
    vectorization_mode: str | None = None,
    progress: bool = True,
    name: str | None = None,
    reset_options: dict[str, Any] | None = None,
    success_steps: int | None = None,
) -> EvalResult:
    """Evaluate a policy, a checkpoint directory, or a list of them (training seeds) on
    ``env_id``: success (+ Wilson 95% CI), reward, behaviour entropy, modes, lengths, latency,
    NFE and active parameters.

    Episode ``j`` starts from ``env.reset(seed=seed + j // rollouts_per_context)``, whatever the
    policy or ``num_envs``, so comparisons are paired; the policy's sampling noise is seeded
    from ``seed`` too. ``rollouts_per_context > 1`` repeats each start context for D3IL's
    conditional entropy. Works for any registered id with flat Box spaces; tasks without modes
    report ``entropy = None``. ``policy="expert"`` evaluates the task's scripted expert.
    ``reset_options`` go to every ``reset`` (e.g. Kitchen's perturbed starts,
    ``{"perturb": 1.0}``).
    Success is the env's own flag, ``info["is_success"]`` (Gymnasium's key, every ``vfp/*``
    env), or ``info["success"]`` for envs that report only that (Meta-World, Adroit, the
    mazes), at an episode's last step; with ``success_steps`` N instead: on at least N of its
    steps (DP3's Adroit rule, goal reached on more than 20 steps for the pen: N = 21).
    ``Meta-World/MT1`` (``env_kwargs={"env_name": task}``) is resolved to ``vfp/MetaWorld-v0``.
    """
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be positive, got {n_episodes}")
    if success_steps is not None:
        check_int("success_steps", success_steps, 1, " or None")
    import torch

    torch.set_flush_denormal(True)  # denormals slow CPU inference many-fold; no effect on GPU
    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    vfp_envs.task_class(env_id)  # an unknown id fails here, listing the registered ones
    if isinstance(policy, list | tuple):
        results = [
            evaluate(
                p,
                env_id,
                n_episodes,
                seed,
                num_envs,
                env_kwargs,
                rollouts_per_context,
                vectorization_mode,
                progress,
                name,
                reset_options,
                success_steps,
            )
            for p in policy
        ]
        return combine_seeds(results, name)
    return _evaluate_one(
        policy,
        env_id,
        n_episodes,
        seed,
        num_envs,
        env_kwargs or {},
        rollouts_per_context,
        vectorization_mode,
        progress,
        name,
        reset_options or {},
        success_steps,
    )


def _evaluate_one(
    policy,
    env_id,
    n_episodes,
    seed,
    num_envs,
    env_kwargs,
    rollouts_per_context,
    vectorization_mode,
    progress,
    name,
    reset_options,
    success_steps,
) -> EvalResult:
    import torch

    start = time.perf_counter()
    num_envs = max(1, min(num_envs or min(8, n_episodes), n_episodes))
    if vectorization_mode is None:  # the task's, measured (docs/scaling.md)
        declared = vfp_envs.task_spec(env_id).vectorization_mode
        vectorization_mode = declared if num_envs > 1 and (os.cpu_count() or 1) > 1 else "sync"
    is_expert = isinstance(policy, str) and policy == "expert"
    if not is_expert:
        policy, default_name = _resolve(policy)
    env = gym.make_vec(
        env_id,
        num_envs=num_envs,
        vectorization_mode=vectorization_mode,
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.DISABLED},
        wrappers=[_ErrorGuard],
        **env_kwargs,
    )
    try:
        if is_expert:
            agent, label, policy_obj = (
                ExpertAgent(env_id, num_envs, seed, env_kwargs),
                "expert",
                None,
            )
        else:
            _check_dims(policy, env, env_id)
            import policies

            policy.eval()
            agent = policies.ActionChunkController(policy, num_envs=num_envs, seed=seed)
            label, policy_obj = name or default_name, policy
        probe = gym.make(env_id, **env_kwargs)
        task = vfp_envs.task_of(probe)
        num_modes, modes_need_success = int(task.num_modes or 0), bool(task.modes_need_success)
        levels = int(getattr(task, "return_levels", 0) or 0)
        probe.close()
        torch.manual_seed(seed)
        rollouts = _rollouts(
            env, agent, n_episodes, seed, rollouts_per_context, progress, label, reset_options,
            success_steps,
        )  # fmt: skip
    finally:
        env.close()

    successes = [r["success"] for r in rollouts]
    modes = [r["mode"] for r in rollouts]
    counted = [
        s or (not modes_need_success and m >= 0) for m, s in zip(modes, successes, strict=True)
    ]
    counted_modes = [m for m, c in zip(modes, counted, strict=True) if c]
    counts = [0] * num_modes
    for m in counted_modes:
        if 0 <= m < num_modes:
            counts[m] += 1
    entropy = entropy_c = None
    if num_modes >= 2:
        entropy = behaviour_entropy(counted_modes, num_modes)
        if rollouts_per_context > 1:  # one rollout per context: conditional entropy is 0
            contexts = [r["context"] for r, c in zip(rollouts, counted, strict=True) if c]
            entropy_c = conditional_behaviour_entropy(counted_modes, contexts, num_modes)
    lat_med = lat_p95 = None
    if policy_obj is not None:
        lat_med, lat_p95 = measure_latency(policy_obj, rollouts[0]["obs"][0])
    k = int(sum(successes))
    returns = [float(r["return"]) for r in rollouts]
    shares = [float(np.mean([x >= j for x in returns])) for j in range(1, levels + 1)]
    return EvalResult(
        env_id=env_id,
        policy=label,
        n_episodes=n_episodes,
        seed=seed,
        success_rate=k / n_episodes,
        success_ci=wilson_interval(k, n_episodes),
        reward_mean=float(np.mean([r["return"] for r in rollouts])),
        entropy=entropy,
        entropy_conditional=entropy_c,
        mode_counts=counts,
        undetermined_successes=sum(1 for m in counted_modes if m < 0),
        episode_length_mean=float(np.mean([r["length"] for r in rollouts])),
        latency_ms_median=lat_med,
        latency_ms_p95=lat_p95,
        nfe=getattr(policy_obj, "nfe", None),
        prior_nfe=getattr(policy_obj, "prior_nfe", None),
        active_parameters=policy_obj.active_parameters() if policy_obj is not None else None,
        wall_time_s=time.perf_counter() - start,
        num_envs=num_envs,
        errors=[f"episode {j}: {r['error']}" for j, r in enumerate(rollouts) if r["error"]],
        episode_lengths=[r["length"] for r in rollouts],
        episode_success=successes,
        episode_modes=modes,
        trajectories=[r["obs"] for r in rollouts],
        chosen_experts=[r["experts"] for r in rollouts],
        return_shares=shares or None,
        episode_returns=returns,
        success_steps=success_steps,
    )


def _info_at(info: dict[str, Any], key: str, i: int, default: Any) -> Any:
    if key in info and info.get(f"_{key}", np.ones(len(info[key]), bool))[i]:
        return info[key][i]
    return default


#: Info keys of an env's success flag, in the order they are looked for.
SUCCESS_KEYS = ("is_success", "success")


def _success_at(info: dict[str, Any], i: int) -> bool:
    for key in SUCCESS_KEYS:
        if key in info:
            return bool(_info_at(info, key, i, False))
    return False


def _new_episode(first_obs: np.ndarray) -> dict[str, Any]:
    return {"obs": [first_obs], "experts": [], "return": 0.0, "flagged": 0}


def _rollouts(
    env, agent, n_episodes, seed, per_context, progress, label, options, success_steps=None
) -> list[dict]:
    """Run ``n_episodes`` episodes; episode j is reset with seed + j // per_context (and the
    reset ``options``); success as :func:`evaluate` says."""
    n = env.num_envs
    next_episode = n
    slot = np.arange(n)  # episode running in each env (>= n_episodes: idle)
    seeds = [seed + int(j) // per_context for j in slot]
    obs, _ = env.reset(seed=seeds, options=dict(options))
    agent.reset()
    live = {j: _new_episode(obs[j]) for j in range(n)}
    done: dict[int, dict] = {}
    bar = tqdm(total=n_episodes, desc=f"eval {label}", unit="ep", disable=not progress)
    while len(done) < n_episodes:
        actions = agent.act(obs)
        chosen = getattr(agent, "last_info", {}).get("expert")
        obs, reward, terminated, truncated, info = env.step(actions)
        ended = np.zeros(n, dtype=bool)
        for i in range(n):
            j = int(slot[i])
            if j >= n_episodes:  # idle: never recorded, but reset when its episode ends
                ended[i] = bool(terminated[i] or truncated[i])
                continue
            ep = live[j]
            ep["obs"].append(obs[i])
            ep["return"] += float(reward[i])
            ep["experts"].append(-1 if chosen is None else int(chosen[i]))
            if success_steps is not None:
                ep["flagged"] += _success_at(info, i)
            if terminated[i] or truncated[i]:
                ep.update(
                    success=_success_at(info, i)
                    if success_steps is None
                    else ep["flagged"] >= success_steps,
                    mode=int(_info_at(info, "mode", i, -1)),
                    error=_info_at(info, "error", i, None),
                    length=len(ep["experts"]),
                    context=seed + j // per_context,
                )
                ep["obs"] = np.asarray(ep["obs"], dtype=np.float32)
                ep["experts"] = np.asarray(ep["experts"], dtype=np.int64)
                done[j] = live.pop(j)
                bar.update(1)
                slot[i] = next_episode
                next_episode += 1
                # Reset even when no episode is left for it: with autoreset DISABLED a done
                # env must not be stepped again.
                ended[i] = True
        if ended.any():
            reset_seeds = [
                seed + int(slot[i]) // per_context if ended[i] and slot[i] < n_episodes else None
                for i in range(n)
            ]
            new_obs, _ = env.reset(seed=reset_seeds, options={**options, "reset_mask": ended})
            obs = np.where(ended[:, None], new_obs, obs)
            agent.reset(ended)
            for i in np.flatnonzero(ended & (slot < n_episodes)):
                live[int(slot[i])] = _new_episode(obs[i])
    bar.close()
    return [done[j] for j in range(n_episodes)]


def combine_seeds(results: Sequence[EvalResult], name: str | None = None) -> EvalResult:
    """Mean +- std over training seeds (the paper's protocol); pooled CI and mode counts."""
    first = results[0]
    rates = [r.success_rate for r in results]
    ents = [r.entropy for r in results if r.entropy is not None]
    n = sum(r.n_episodes for r in results)
    k = sum(round(r.success_rate * r.n_episodes) for r in results)
    counts = np.sum([r.mode_counts for r in results], axis=0).astype(int).tolist()
    return EvalResult(
        env_id=first.env_id,
        policy=name or first.policy.split("-seed")[0],
        n_episodes=first.n_episodes,
        seed=first.seed,
        success_rate=float(np.mean(rates)),
        success_ci=wilson_interval(k, n),
        reward_mean=float(np.mean([r.reward_mean for r in results])),
        entropy=float(np.mean(ents)) if ents else None,
        entropy_conditional=(
            float(np.mean([r.entropy_conditional for r in results]))
            if first.entropy_conditional is not None
            else None
        ),
        mode_counts=counts if first.mode_counts else [],
        undetermined_successes=sum(r.undetermined_successes for r in results),
        episode_length_mean=float(np.mean([r.episode_length_mean for r in results])),
        latency_ms_median=first.latency_ms_median,
        latency_ms_p95=first.latency_ms_p95,
        nfe=first.nfe,
        prior_nfe=first.prior_nfe,
        active_parameters=first.active_parameters,
        wall_time_s=float(sum(r.wall_time_s for r in results)),
        num_envs=first.num_envs,
        errors=[e for r in results for e in r.errors],
        success_std=float(np.std(rates)),
        entropy_std=float(np.std(ents)) if ents else None,
        per_seed=[r.to_dict() for r in results],
        episode_lengths=[x for r in results for x in r.episode_lengths],
        episode_success=[x for r in results for x in r.episode_success],
        episode_modes=[x for r in results for x in r.episode_modes],
        trajectories=[x for r in results for x in r.trajectories],
        chosen_experts=[x for r in results for x in r.chosen_experts],
        return_shares=(
            np.mean([r.return_shares for r in results], axis=0).tolist()
            if all(r.return_shares for r in results)
            else None
        ),
        episode_returns=[x for r in results for x in r.episode_returns],
        success_steps=first.success_steps,
    )
