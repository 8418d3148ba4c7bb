"""Write rendered episodes to video files (headless: set ``MUJOCO_GL=egl`` or ``osmesa``)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

__all__ = ["write_video", "record_episode"]


def write_video(frames: Iterable[np.ndarray], path: str | os.PathLike, fps: int = 10) -> Path:
    """Write RGB ``frames`` (H, W, 3 uint8) to ``path`` (``.mp4`` through imageio-ffmpeg, or ``.gif``)."""
    import imageio.v2 as imageio

    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("write_video needs at least one frame")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    elif path.suffix == ".mp4":
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    else:
        raise ValueError(f"unsupported video suffix {path.suffix!r}; use .mp4 or .gif")
    return path


def record_episode(env, policy, path, *, seed: int | None = None, max_steps: int | None = None) -> dict:
    """Run ``policy(obs, info) -> action`` on a gymnasium task with ``render_mode="rgb_array"``.

    Writes the video and returns the episode's metrics (return, steps, success, dropped, psi).
    """
    obs, info = env.reset(seed=seed)
    frames, total, steps = [env.render()], 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated) and (max_steps is None or steps < max_steps):
        obs, reward, terminated, truncated, info = env.step(policy(obs, info))
        frames.append(env.render())
        total += reward
        steps += 1
    write_video(frames, path, fps=env.metadata["render_fps"])
    return {
        "return": total,
        "steps": steps,
        "success": bool(info["success"]),
        "dropped": bool(info["dropped"]),
        "psi_deg": float(np.degrees(info["psi"])),  # since the last full rotation in continuous mode
        **({"rotations": int(info["rotations"])} if "rotations" in info else {}),
        "video": str(path),
    }
