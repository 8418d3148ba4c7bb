"""Write rendered episodes to video files (headless: set ``MUJOCO_GL=egl`` or ``osmesa``).

:func:`record_episode` runs a controller on a gymnasium task with ``render_mode="rgb_array"``, stamps every
frame with what a viewer needs to follow it (:func:`overlay_text`: simulated time, rotations, speed, the
controller in charge, drops) and writes the video, plus a strip of evenly spaced frames (:func:`frame_strip`)
for documents that cannot play one.

Examples:
    >>> import numpy as np
    >>> frames = [np.full((48, 64, 3), 40 * i, np.uint8) for i in range(5)]
    >>> frame_strip(frames, 3, scale=0.5, gap=2).shape  # frames 0, 2 and 4 at half size, 2 px apart
    (24, 100, 3)
    >>> stamped = overlay_text(frames[0], status_lines(1.5, "policy", rotations=2, speed_deg_s=80.0))
    >>> stamped.shape, bool((stamped != frames[0]).any())
    ((48, 64, 3), True)
"""
from __future__ import annotations

import functools
import math
import os
from collections import deque
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

__all__ = ["write_video", "record_episode", "overlay_text", "status_lines", "frame_strip"]


def write_video(frames: Iterable[np.ndarray], path: str | os.PathLike, fps: int = 10) -> Path:
    """Write RGB ``frames`` (H, W, 3 uint8) to ``path`` (``.mp4`` through imageio-ffmpeg, or ``.gif``).

    ``frames`` may be a generator: frames are encoded as they come, so a long recording is never held in memory.
    """
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix not in (".mp4", ".gif"):
        raise ValueError(f"unsupported video suffix {path.suffix!r}; use .mp4 or .gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    options = dict(duration=1.0 / fps, loop=0) if path.suffix == ".gif" else dict(fps=fps, macro_block_size=1)
    count = 0
    with imageio.get_writer(path, mode="I", **options) as writer:
        for frame in frames:
            writer.append_data(np.asarray(frame, dtype=np.uint8))
            count += 1
    if not count:
        path.unlink(missing_ok=True)
        raise ValueError("write_video needs at least one frame")
    return path


def status_lines(time_s: float, controller: str, *, rotations: int | None = None, speed_deg_s: float | None = None,
                 speed_window_s: float | None = None, drops: int | None = None) -> list[str]:
    """The overlay's lines: simulated time, the controller in charge, and those of the rest that are given.

    Examples:
        >>> status_lines(12.34, "mpc", rotations=3, speed_deg_s=75.2, speed_window_s=3.0, drops=1)
        ['t = 12.3 s', 'controller: mpc', 'rotations: 3', 'speed: 75 deg/s (last 3 s)', 'drops: 1']
        >>> status_lines(0.0, "policy", rotations=0, speed_deg_s=None)  # no speed before the first step
        ['t = 0.0 s', 'controller: policy', 'rotations: 0', 'speed: -']
    """
    lines = [f"t = {time_s:.1f} s", f"controller: {controller}"]
    if rotations is not None:
        lines.append(f"rotations: {rotations}")
        window = f" (last {speed_window_s:g} s)" if speed_window_s else ""
        lines.append(f"speed: {round(speed_deg_s):d} deg/s{window}" if speed_deg_s is not None else "speed: -")
    if drops is not None:
        lines.append(f"drops: {drops}")
    return lines


def overlay_text(frame: np.ndarray, lines: Sequence[str], *, font_size: int | None = None) -> np.ndarray:
    """``frame`` with ``lines`` written in its top-left corner, white on a translucent dark box (a new array).

    ``font_size`` defaults to 1/24 of the frame's height (20 px on 480 rows), at least 8 px.
    """
    from PIL import Image, ImageDraw

    frame = np.asarray(frame, dtype=np.uint8)
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"overlay_text needs an RGB frame of shape (H, W, 3), got {frame.shape}")
    size = font_size if font_size is not None else max(8, frame.shape[0] // 24)
    font = _font(size)
    pad, step = max(2, size // 3), int(size * 1.25)
    width = max((font.getlength(line) for line in lines), default=0)
    box_w, box_h = min(frame.shape[1], int(width) + 2 * pad), min(frame.shape[0], len(lines) * step + 2 * pad)
    # Only the box's corner is composited, not the whole frame (a video has hundreds of them).
    corner = Image.fromarray(frame[:box_h, :box_w]).convert("RGBA")
    layer = Image.new("RGBA", corner.size, (0, 0, 0, 150))
    draw = ImageDraw.Draw(layer)
    for i, line in enumerate(lines):
        draw.text((pad, pad + i * step), line, font=font, fill=(255, 255, 255, 255))
    out = frame.copy()
    out[:box_h, :box_w] = np.asarray(Image.alpha_composite(corner, layer).convert("RGB"))
    return out


@functools.lru_cache(maxsize=8)
def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)  # Pillow's bundled scalable font: no system fonts needed


def frame_strip(frames: Sequence[np.ndarray], n: int = 6, *, scale: float = 1.0, gap: int = 4) -> np.ndarray:
    """``n`` evenly spaced ``frames`` (the first and the last among them) side by side, ``gap`` white columns apart.

    Each frame is resized by ``scale``; all must share one shape. With fewer than ``n`` frames, all are shown.
    """
    from PIL import Image

    if not frames:
        raise ValueError("frame_strip needs at least one frame")
    if n < 1 or not scale > 0 or gap < 0:
        raise ValueError(f"frame_strip needs n >= 1, scale > 0 and gap >= 0, got n={n}, scale={scale}, gap={gap}")
    shapes = {np.shape(f) for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"frame_strip needs frames of one shape, got {sorted(shapes)}")
    picks = np.unique(np.round(np.linspace(0, len(frames) - 1, min(n, len(frames)))).astype(int))
    h, w = frames[0].shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    tiles = [np.asarray(Image.fromarray(np.asarray(frames[i], np.uint8)).resize(size, Image.LANCZOS)) for i in picks]
    spacer = np.full((size[1], gap, 3), 255, np.uint8)
    return np.concatenate([part for tile in tiles for part in (tile, spacer)][:-1], axis=1)


class _Thinned:
    """Every ``stride``-th of a stream of frames, the stride doubling to keep at most ``4 * n`` of them.

    What :func:`frame_strip` picks from when a recording's length is not known in advance, without holding it all.
    """

    def __init__(self, n: int):
        self.cap, self.stride, self.kept, self.last = 4 * max(n, 1), 1, [], None

    def add(self, index: int, frame: np.ndarray) -> None:
        self.last = (index, frame)
        if index % self.stride == 0:
            self.kept.append((index, frame))
            if len(self.kept) > self.cap:
                self.stride *= 2
                self.kept = [(i, f) for i, f in self.kept if i % self.stride == 0]

    def frames(self) -> list[np.ndarray]:
        kept = self.kept if self.kept[-1][0] == self.last[0] else [*self.kept, self.last]  # the end is shown
        return [f for _, f in kept]


def record_episode(env, policy, path, *, seed: int | None = None, max_steps: int | None = None,
                   reset_on_end: bool = False, controller: str | Callable[[], str] = "policy", overlay: bool = True,
                   speed_window_s: float = 3.0, strip_path=None, strip_frames: int = 6, strip_scale: float = 0.5) -> dict:
    """Run ``policy(obs, info) -> action`` on a gymnasium task with ``render_mode="rgb_array"`` and film it.

    The recording ends with the episode (or after ``max_steps`` steps); with ``reset_on_end=True`` it runs on
    for ``max_steps`` steps, an ended episode (a drop, or a success of a task that is not continuous) reset and
    counted, as on a rig. Each frame carries an overlay (``overlay=False``: none) of the simulated time, the
    controller in charge (``controller``: a name, or a callable returning the name of the one that chose the
    last action, e.g. ``"mpc"`` or ``"shield"``), and, on the rotation task, the rotations completed and the
    rotation speed over the last ``speed_window_s`` seconds; with ``reset_on_end``, the drops too.
    ``strip_path``: also write a PNG of ``strip_frames`` evenly spaced frames, each scaled by ``strip_scale``.

    Returns the recording's metrics: ``return``, ``steps``, ``sim_time_s``, ``episodes`` (resets included),
    ``drops``, ``dropped`` (any drop), ``success`` (any success: a full rotation on the rotation task),
    ``psi_deg`` (at the end: since the last full rotation in continuous mode), on the rotation task
    ``rotations`` (all episodes') and ``speed_deg_s`` (their full turns over the whole recording's time, as
    :func:`~torchrl_mpc.evaluation.evaluate_consecutive` counts it), ``frame_size`` (H, W), ``video`` and
    ``strip`` (or ``None``).
    """
    if reset_on_end and max_steps is None:
        raise ValueError("record_episode(reset_on_end=True) needs max_steps: the recording has no other end")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
    if not speed_window_s > 0:
        raise ValueError(f"speed_window_s must be > 0 s, got {speed_window_s}")
    name = controller if callable(controller) else (lambda: controller)
    continuous = bool(getattr(getattr(env, "unwrapped", env), "continuous", False))  # psi restarts per rotation
    state = dict(total=0.0, steps=0, time=0.0, episodes=1, drops=0, done_rotations=0, success=False, dropped=False,
                 base_deg=0.0, info=None, who=name())
    strip = _Thinned(strip_frames)
    angles = deque()  # (time, cumulative angle): the speed's window

    def run_angle(info) -> float:
        """Degrees turned in the current episode (psi, plus the full rotations it restarted from)."""
        rotations = int(info.get("rotations", 0)) if continuous else 0
        return math.degrees(float(info["psi"])) + 360.0 * rotations

    def stamp(frame):
        info = state["info"]
        if overlay:
            rotating = "rotations" in info
            speed = None
            if rotating and len(angles) > 1:
                (t0, a0), (t1, a1) = angles[0], angles[-1]
                speed = (a1 - a0) / (t1 - t0)
            frame = overlay_text(frame, status_lines(
                state["time"], state["who"],
                rotations=state["done_rotations"] + int(info["rotations"]) if rotating else None,
                speed_deg_s=speed, speed_window_s=speed_window_s, drops=state["drops"] if reset_on_end else None))
        strip.add(state["steps"], frame)
        return frame

    def frames():
        obs, state["info"] = env.reset(seed=seed)
        angles.append((0.0, 0.0))
        yield stamp(env.render())
        while max_steps is None or state["steps"] < max_steps:
            action = policy(obs, state["info"])
            state["who"] = name()
            obs, reward, terminated, truncated, info = env.step(action)
            state["info"], state["total"], state["steps"] = info, state["total"] + reward, state["steps"] + 1
            state["time"] += float(info.get("control_period", 1.0 / env.metadata["render_fps"]))
            state["success"] |= bool(info["success"])
            state["dropped"] |= bool(info["dropped"])
            state["drops"] += bool(info["dropped"])
            # The angle the object turns while it falls is no rotation in hand: a drop holds the count.
            angle = angles[-1][1] if info["dropped"] else state["base_deg"] + run_angle(info)
            angles.append((state["time"], angle))
            while angles[0][0] < state["time"] - speed_window_s - 1e-9:
                angles.popleft()
            yield stamp(env.render())
            if terminated or truncated:
                if not reset_on_end or state["steps"] >= max_steps:
                    break
                # The next episode starts where this one's angle ended, so the speed never jumps at a reset.
                state["base_deg"], state["done_rotations"] = angle, state["done_rotations"] + int(info.get("rotations", 0))
                obs, state["info"] = env.reset()
                state["episodes"] += 1

    write_video(frames(), path, fps=env.metadata["render_fps"])
    info = state["info"]
    strip_file = None
    if strip_path is not None:
        from PIL import Image

        strip_file = Path(strip_path)
        strip_file.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(frame_strip(strip.frames(), strip_frames, scale=strip_scale)).save(strip_file)
    metrics = {
        "return": state["total"],
        "steps": state["steps"],
        "sim_time_s": state["time"],
        "episodes": state["episodes"],
        "drops": state["drops"],
        "dropped": state["dropped"],
        "success": state["success"],
        "psi_deg": float(np.degrees(info["psi"])),  # since the last full rotation in continuous mode
        "frame_size": list(strip.last[1].shape[:2]),
        "video": str(path),
        "strip": None if strip_file is None else str(strip_file),
    }
    if "rotations" in info:
        metrics["rotations"] = state["done_rotations"] + int(info["rotations"])
        # As evaluate_consecutive counts it: full rotations over the whole recording, the time lost to drops included.
        metrics["speed_deg_s"] = 360.0 * metrics["rotations"] / state["time"] if state["time"] > 0 else 0.0
    return metrics
