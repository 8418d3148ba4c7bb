"""Logging a hand rig: a :class:`HandInterface` wrapper that records what was sent and read, tick by tick.

:class:`HandRecorder` wraps any hand (the :class:`~torchrl_mpc.envs.hardware.MujocoPlant` or a lab's driver for a
real Allegro rig) and forwards every call unchanged; on the side it keeps, per control tick, the joint targets sent,
the joint positions and object pose read, the rig's ``time`` and ``tick_start`` and the command's ``missed_ticks``.
:meth:`HandRecorder.save` writes that log as one file (tensors and JSON metadata, loadable without unpickling);
:meth:`HandRecording.load` reads it back. :func:`torchrl_mpc.envs.identification.identify` fits hand parameters to it.

A tick's row is the reading the command was computed from plus the command: episode ``e`` holds ``T`` commands
and ``T + 1`` readings (reading 0 after :meth:`~HandInterface.reset`, reading ``k + 1`` after tick ``k``). The
recorder keeps the caller's own readings (so a noisy plant's draws are the same with or without it); where the
caller sent a command, reset, or saved without having read, the recorder reads once itself.

Examples:
    >>> from torchrl_mpc.envs.hardware import MujocoPlant
    >>> from torchrl_mpc.envs.scene import HOME_QPOS
    >>> hand = HandRecorder(MujocoPlant("hex45", gap="nominal", seed=0))
    >>> hand.reset(HOME_QPOS)
    >>> for _ in range(3):
    ...     q = hand.read_joints()
    ...     hand.send_joint_targets(HOME_QPOS); hand.wait_for_next_tick()
    >>> recording = hand.recording()
    >>> recording.n_ticks, tuple(recording.episodes[0]["joint_pos"].shape)
    (3, (4, 16))
"""
from __future__ import annotations

import io
import json
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchrl_mpc.atomic_files import write_bytes_atomic
from torchrl_mpc.envs.hardware import HandInterface, MujocoPlant
from torchrl_mpc.envs.scene import JOINT_NAMES

__all__ = ["HandRecorder", "HandRecording", "RecordingError", "RECORDING_FORMAT"]

#: The ``format`` entry of a recording file (with ``version``), so another torch file is told apart.
RECORDING_FORMAT = "torchrl_mpc.hand_recording"
_VERSION = 1

# Per-episode arrays: name -> (dtype, trailing shape); the leading dimension is T (commands) or T + 1 (readings).
_READINGS = {"joint_pos": (np.float64, "J"), "object_pos": (np.float64, 3), "object_quat": (np.float64, 4),
             "time": (np.float64, None), "tick_start": (np.float64, None)}
_COMMANDS = {"joint_targets": (np.float64, "J"), "sent": (np.bool_, None), "missed_ticks": (np.int64, None)}


class RecordingError(ValueError):
    """A recording file or object cannot be used: missing parts, wrong shapes, not a hand recording."""


class HandRecording:
    """A log of one or more episodes on a hand rig (what :class:`HandRecorder` produces).

    Args:
        episodes: one dict per episode (from a reset) of numpy arrays: ``home`` (J,), ``joint_targets`` (T, J),
            ``sent`` (T,) bool (False: no command came that tick, the rig held the previous one),
            ``missed_ticks`` (T,), and the readings ``joint_pos`` (T + 1, J), ``object_pos`` (T + 1, 3),
            ``object_quat`` (T + 1, 4, w x y z), ``time`` (T + 1,), ``tick_start`` (T + 1,).

    Keyword Args:
        control_dt: the rig's control period (s).
        meta: JSON-serialisable notes (the rig, the hand's driver, what excitation ran; a plant adds its truth).

    Examples:
        >>> import tempfile, pathlib
        >>> J = len(JOINT_NAMES)
        >>> episode = dict(home=np.zeros(J), joint_targets=np.zeros((2, J)), sent=np.ones(2, bool),
        ...                missed_ticks=np.zeros(2, np.int64), joint_pos=np.zeros((3, J)), object_pos=np.zeros((3, 3)),
        ...                object_quat=np.tile([1.0, 0, 0, 0], (3, 1)), time=np.arange(3) * 0.1, tick_start=np.zeros(3))
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "rig.pt"
        >>> _ = HandRecording([episode], control_dt=0.1, meta={"rig": "lab A"}).save(path)
        >>> loaded = HandRecording.load(path)
        >>> loaded.n_ticks, loaded.meta["rig"], loaded.control_dt
        (2, 'lab A', 0.1)
    """

    def __init__(self, episodes: list[dict[str, np.ndarray]], *, control_dt: float, meta: dict | None = None):
        if not isinstance(control_dt, (int, float)) or isinstance(control_dt, bool) or not control_dt > 0:
            raise RecordingError(f"HandRecording control_dt must be a number > 0 (s), got {control_dt!r}")
        self.control_dt = float(control_dt)
        self.meta = dict(meta or {})
        try:
            json.dumps(self.meta)
        except TypeError as err:
            raise RecordingError(f"HandRecording meta must be JSON-serialisable: {err}") from None
        self.episodes = [self._checked(e, i) for i, e in enumerate(episodes)]
        if not self.episodes:
            raise RecordingError("HandRecording needs at least one episode (reset the hand before recording)")
        joints = {e["joint_pos"].shape[1] for e in self.episodes}
        if len(joints) != 1:
            raise RecordingError(f"HandRecording episodes disagree on the joint count: {sorted(joints)}")

    @staticmethod
    def _checked(episode: dict, i: int) -> dict[str, np.ndarray]:
        expected = {"home", *_READINGS, *_COMMANDS}
        if not isinstance(episode, dict) or set(episode) != expected:
            got = sorted(episode) if isinstance(episode, dict) else type(episode).__name__
            raise RecordingError(f"recording episode {i} must hold exactly {sorted(expected)}; got {got}")
        out = {k: np.asarray(v) for k, v in episode.items()}
        n_joints = out["home"].shape[0] if out["home"].ndim == 1 else None
        n_ticks = len(out["joint_targets"])
        for names, rows in ((_READINGS, n_ticks + 1), (_COMMANDS, n_ticks)):
            for name, (dtype, tail) in names.items():
                tail = () if tail is None else (n_joints if tail == "J" else tail,)
                if out[name].shape != (rows, *tail):
                    raise RecordingError(f"recording episode {i}: {name} has shape {out[name].shape}, expected "
                                         f"{(rows, *tail)} ({n_ticks} commands, {n_ticks + 1} readings, "
                                         f"{n_joints} joints)")
                out[name] = out[name].astype(dtype)
        for name in ("home", "joint_targets", "joint_pos"):
            if not np.all(np.isfinite(out[name])):
                raise RecordingError(f"recording episode {i}: {name} holds NaN or infinity")
        return out

    @property
    def n_joints(self) -> int:
        return int(self.episodes[0]["joint_pos"].shape[1])

    @property
    def n_ticks(self) -> int:
        """Commands over all episodes."""
        return sum(len(e["joint_targets"]) for e in self.episodes)

    # -- files --------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the recording to ``path`` crash-safely (temp file, fsync, rename): the old file or the new, never half.

        The file is a ``torch.save`` of tensors, strings and numbers only (loadable with ``weights_only=True``);
        the metadata is a JSON string inside it.
        """
        payload = {
            "format": RECORDING_FORMAT,
            "version": _VERSION,
            "meta_json": json.dumps({
                "control_dt": self.control_dt,
                "joint_names": list(JOINT_NAMES) if self.n_joints == len(JOINT_NAMES) else None,
                "meta": self.meta,
            }),
            "episodes": [{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in e.items()} for e in self.episodes],
        }
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        return write_bytes_atomic(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "HandRecording":
        """Read a file written by :meth:`save`; a missing, damaged or foreign file raises naming ``path``."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no hand recording at {path}")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError:
            # Never retried with weights_only=False: that would run whatever the file names.
            raise RecordingError(f"cannot load {path}: it would need full unpickling, which a hand recording never "
                                 "does (tensors and plain values only); the file is damaged or not a hand recording. "
                                 "Do not load it with weights_only=False") from None
        except (RuntimeError, EOFError, OSError, ValueError) as err:
            raise RecordingError(f"cannot load {path}: {type(err).__name__}: {err}. The file is damaged, truncated "
                                 "or not a hand recording; record it again") from None
        if not isinstance(payload, dict) or payload.get("format") != RECORDING_FORMAT:
            raise RecordingError(f"{path} is not a hand recording (no format {RECORDING_FORMAT!r} entry): was it "
                                 "written by HandRecorder.save / HandRecording.save?")
        if payload.get("version") != _VERSION:
            raise RecordingError(f"{path} is a hand recording of version {payload.get('version')!r}; this code reads "
                                 f"version {_VERSION}")
        try:
            meta = json.loads(payload["meta_json"])
            episodes = [{k: v.numpy() for k, v in e.items()} for e in payload["episodes"]]
            return cls(episodes, control_dt=meta["control_dt"], meta=meta["meta"])
        except (KeyError, TypeError, AttributeError, json.JSONDecodeError) as err:
            raise RecordingError(f"{path} is a damaged hand recording ({type(err).__name__}: {err}); record it "
                                 "again") from None
        except RecordingError as err:
            raise RecordingError(f"{path}: {err}") from None


class HandRecorder(HandInterface):
    """A :class:`HandInterface` that forwards every call to ``hand`` and records each tick on the side.

    Args:
        hand: the hand to drive (a :class:`~torchrl_mpc.envs.hardware.MujocoPlant` or a real rig's driver).

    Keyword Args:
        meta: JSON-serialisable notes saved with the recording (rig, driver version, excitation).

    Task code uses it in place of the hand (``RotationEnv(hand=HandRecorder(driver))`` or a loop of your own);
    :meth:`recording` / :meth:`save` give what was logged so far. A plant adds its ground truth to the metadata
    (``meta["plant"]``: object, timestep, each episode's gap draw and hand model), a real rig has none.
    Attributes of the wrapped hand beyond :class:`HandInterface` (a plant's ``sample``, ``object_contacts``,
    ``seed``) are reached through the recorder, so the task's ground-truth info stays as it was.

    Examples:
        >>> import tempfile, pathlib
        >>> from torchrl_mpc.envs.scene import HOME_QPOS
        >>> hand = HandRecorder(MujocoPlant("hex45", gap="nominal", seed=0), meta={"note": "doctest"})
        >>> hand.reset(HOME_QPOS)
        >>> hand.send_joint_targets(HOME_QPOS + 0.1); hand.wait_for_next_tick()
        >>> path = hand.save(pathlib.Path(tempfile.mkdtemp()) / "log.pt")
        >>> HandRecording.load(path).meta["note"], HandRecording.load(path).n_ticks
        ('doctest', 1)
    """

    def __init__(self, hand: HandInterface, *, meta: dict | None = None):
        if not isinstance(hand, HandInterface):
            raise TypeError(f"HandRecorder needs a HandInterface to wrap, got {type(hand).__name__}")
        self.hand = hand
        self.control_dt = hand.control_dt
        self.meta = dict(meta or {})
        self._done: list[dict[str, np.ndarray]] = []
        self._episode: dict[str, Any] | None = None
        self._truth: list[dict] = []

    # -- bookkeeping --------------------------------------------------------------------------
    def _take_reading(self) -> None:
        """Complete the current tick's reading, reading the hand itself for what the caller did not read."""
        ep = self._episode
        if ep["joints"] is None:
            ep["joints"] = np.asarray(self.hand.read_joints(), dtype=np.float64).copy()
        if ep["pose"] is None:
            pos, quat = self.hand.read_object_pose()
            ep["pose"] = (np.asarray(pos, dtype=np.float64).copy(), np.asarray(quat, dtype=np.float64).copy())
        if len(ep["joint_pos"]) == len(ep["joint_targets"]):  # this tick's reading is not logged yet
            ep["joint_pos"].append(ep["joints"])
            ep["object_pos"].append(ep["pose"][0])
            ep["object_quat"].append(ep["pose"][1])
            ep["time"].append(float(self.hand.time))
            ep["tick_start"].append(float(self.hand.tick_start))

    def _finished(self, ep: dict[str, Any]) -> dict[str, np.ndarray]:
        if not ep["commanded"]:
            self._take_reading()
        # A command sent but whose tick has not run yet has no outcome: it is left out.
        n = len(ep["joint_pos"]) - 1
        return dict(
            home=ep["home"],
            joint_targets=np.array(ep["joint_targets"][:n], dtype=np.float64).reshape(n, len(ep["home"])),
            sent=np.array(ep["sent"][:n], dtype=bool),
            missed_ticks=np.array(ep["missed_ticks"][:n], dtype=np.int64),
            joint_pos=np.array(ep["joint_pos"]),
            object_pos=np.array(ep["object_pos"]).reshape(-1, 3),
            object_quat=np.array(ep["object_quat"]).reshape(-1, 4),
            time=np.array(ep["time"]),
            tick_start=np.array(ep["tick_start"]),
        )

    def recording(self) -> HandRecording:
        """What was logged so far, as a :class:`HandRecording` (the last tick's reading is taken if still missing)."""
        if self._episode is None and not self._done:
            raise RecordingError("HandRecorder has recorded nothing: reset the hand first")
        episodes = list(self._done)
        if self._episode is not None:
            episodes.append(self._finished(self._episode))
        meta = dict(self.meta, hand=type(self.hand).__name__)
        if isinstance(self.hand, MujocoPlant):
            gap_model = {k: v for k, v in vars(self.hand.gap.model).items() if v is not None}
            meta["plant"] = dict(object=self.hand.object.name, timestep=self.hand.timestep, hand_model=gap_model,
                                 gap_draws=list(self._truth))
        return HandRecording(episodes, control_dt=self.control_dt, meta=meta)

    def save(self, path: str | os.PathLike) -> Path:
        """:meth:`recording` written to ``path`` (see :meth:`HandRecording.save`)."""
        return self.recording().save(path)

    def __getattr__(self, name: str):
        # Only called for what the recorder lacks; "hand" itself missing (mid-construction) is an AttributeError.
        if name == "hand" or name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.hand, name)

    # -- HandInterface, forwarded -------------------------------------------------------------
    def reset(self, home: np.ndarray) -> None:
        if self._episode is not None:  # the last command's outcome is read before the reset moves the hand
            self._done.append(self._finished(self._episode))
        self.hand.reset(home)
        self._episode = dict(home=np.array(home, dtype=np.float64), joints=None, pose=None, commanded=False, joint_pos=[],
                             object_pos=[], object_quat=[], time=[], tick_start=[], joint_targets=[], sent=[],
                             missed_ticks=[])
        if isinstance(self.hand, MujocoPlant) and self.hand.sample is not None:
            self._truth.append(self.hand.sample.as_dict())

    def send_joint_targets(self, targets: np.ndarray) -> None:
        ep = self._episode
        if ep is not None and not ep["commanded"]:
            self._take_reading()  # the reading this command was computed from
        self.hand.send_joint_targets(targets)
        if ep is None:
            return
        row = (np.array(targets, dtype=np.float64), True, int(self.hand.missed_ticks))
        if ep["commanded"]:
            # A second command within one tick: the rig acts on the newest, so the log keeps that one.
            ep["joint_targets"][-1], ep["sent"][-1], ep["missed_ticks"][-1] = row
        else:
            ep["joint_targets"].append(row[0])
            ep["sent"].append(row[1])
            ep["missed_ticks"].append(row[2])
        ep["commanded"] = True

    def wait_for_next_tick(self) -> None:
        ep = self._episode
        if ep is not None and not ep["commanded"]:
            # A tick with no command: the rig holds the previous targets; logged as such, marked not sent.
            self._take_reading()
            ep["joint_targets"].append(np.array(ep["joint_targets"][-1] if ep["joint_targets"] else ep["home"]))
            ep["sent"].append(False)
            ep["missed_ticks"].append(0)
        self.hand.wait_for_next_tick()
        if ep is not None:
            ep["joints"], ep["pose"], ep["commanded"] = None, None, False

    def read_joints(self) -> np.ndarray:
        q = self.hand.read_joints()
        if self._episode is not None:
            self._episode["joints"] = np.asarray(q, dtype=np.float64).copy()
        return q

    def read_object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self.hand.read_object_pose()
        if self._episode is not None:
            self._episode["pose"] = (np.asarray(pos, dtype=np.float64).copy(), np.asarray(quat, dtype=np.float64).copy())
        return pos, quat

    @property
    def missed_ticks(self) -> int:
        return self.hand.missed_ticks

    @property
    def tick_start(self) -> float:
        return self.hand.tick_start

    @property
    def slipped_ticks(self) -> int:
        return self.hand.slipped_ticks

    @property
    def object_lost(self) -> bool:
        return self.hand.object_lost

    @property
    def palm_center(self) -> np.ndarray:
        return self.hand.palm_center

    @property
    def time(self) -> float:
        return self.hand.time
