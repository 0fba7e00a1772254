"""Short rollout videos (mp4 via imageio-ffmpeg; gif when ffmpeg is unavailable)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import vfp_envs


def record_video(
    agent: Any,
    env_id: str,
    path: str | Path,
    n_episodes: int = 3,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    frame_every: int = 2,
    size: int = 320,
) -> Path:
    """Roll out ``agent`` (``reset(mask)`` / ``act(obs[1, D])``) for a few episodes and write
    their frames, one episode after the other, to ``path``. Episode ``j`` uses ``seed + j``."""
    env_id, env_kwargs = vfp_envs.resolve_env(env_id, env_kwargs)
    env = gym.make(env_id, render_mode="rgb_array", width=size, height=size, **env_kwargs)
    fps = max(1, int(env.metadata.get("render_fps", 30)) // frame_every)
    frames: list[np.ndarray] = []
    try:
        for j in range(n_episodes):
            obs, _ = env.reset(seed=seed + j)
            agent.reset(np.ones(1, dtype=bool))
            frames.append(env.render())
            for t in range(10_000):
                obs, _, terminated, truncated, _ = env.step(agent.act(obs[None])[0])
                if t % frame_every == 0 or terminated or truncated:
                    frames.append(env.render())
                if terminated or truncated:
                    frames.extend([frames[-1]] * (fps // 2))  # hold the last frame
                    break
    finally:
        env.close()
    return write_frames(frames, path, fps)


def write_frames(frames: list[np.ndarray], path: str | Path, fps: int) -> Path:
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    except (ImportError, RuntimeError, ValueError):
        path = path.with_suffix(".gif")
        imageio.mimsave(path, frames, duration=1.0 / fps)
    return path
