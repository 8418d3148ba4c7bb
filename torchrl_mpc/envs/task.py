"""Shared machinery of the hand tasks: action mapping, measurement, observation, drops, rendering.

A task is a :class:`gymnasium.Env` that talks to a :class:`~torchrl_mpc.envs.hardware.HandInterface`
only, so the same task code would run on a real rig. Subclasses define the reward and termination.

Action: ``a`` in [-1, 1]^16 maps linearly to joint position targets inside the joint limits
(``-1`` -> lower limit, ``+1`` -> upper limit). Out-of-range actions are clipped; a wrong shape or a
non-finite value raises ``ValueError``.

Drop rule: the object counts as dropped when its measured centre falls below the palm's inner face
(it has left the hand over an edge) or moves more than ``drop_radius`` (0.10 m) from the palm centre, or when
the hand says the object is lost (``HandInterface.object_lost``: a simulated plant whose physics diverged).
A drop terminates the episode with reward -50 and is counted in ``drops`` (cumulative for the env's
lifetime: on a rig each drop costs a manual reset).

An ended episode (terminated or truncated) takes no further step until :meth:`~HandTaskEnv.reset`, and a
closed env none at all: both raise ``RuntimeError`` (on a rig, commands after a drop or after shutdown
would drive a hand nobody is watching). TorchRL's ``GymWrapper`` and collectors reset after ``done``.

Examples:
    >>> slices = obs_slices()
    >>> slices["psi"], slices["prev_action"], ROTATION_OBS_DIM
    (slice(23, 24, None), slice(44, 60, None), 60)
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from torchrl_mpc.envs.hardware import HandInterface, MujocoPlant
from torchrl_mpc.envs.measured_state import MEASURED_STATE_KEY, MEASURED_STATE_LAYOUT, angular_velocity, pack_measured_state
from torchrl_mpc.envs.objects import ObjectSpec
from torchrl_mpc.envs.reality_gap import GAP_FIELDS, RealityGap
from torchrl_mpc.envs.rotations import twist_angle
from torchrl_mpc.envs.scene import HOME_QPOS, action_to_targets, targets_to_action

__all__ = ["HandTaskEnv", "DROP_RADIUS", "ROTATION_OBS_DIM", "obs_slices"]

ROTATION_OBS_DIM = 60
DROP_RADIUS = 0.10  # m from the palm centre: the object is dropped beyond it (or below the palm)
# Observation layout of the paper (order matters: the policy and the tests rely on it).
_OBS_FIELDS = (
    ("joint_pos", 16),
    ("object_pos_rel_palm", 3),
    ("object_quat", 4),
    ("psi", 1),
    ("psi_prev", 1),
    ("joint_vel", 16),
    ("object_linvel", 3),
    ("prev_action", 16),
)


def obs_slices() -> dict[str, slice]:
    """Names of the 60 rotation-observation entries (the reorientation task appends ``goal``)."""
    out, offset = {}, 0
    for name, size in _OBS_FIELDS:
        out[name] = slice(offset, offset + size)
        offset += size
    return out


def _default_view():
    """A free camera framing the hand (palm at z = 0.3 m, fingers towards -x) and the object on it."""
    import mujoco

    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = (-0.04, 0.0, 0.30)
    camera.azimuth, camera.elevation, camera.distance = 140.0, -35.0, 0.40
    return camera


def _add_floor(scene) -> None:
    """A grey floor at z = 0.18 m (the palm is at 0.3 m), drawn into the scene only: the model (the physics) has none."""
    import mujoco

    if scene.ngeom >= scene.maxgeom:
        return  # no room left in the scene: the frame goes without a floor
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_PLANE, np.array([4.0, 4.0, 0.05]),
                        np.array([0.0, 0.0, 0.18]), np.eye(3).ravel(), np.array([0.42, 0.46, 0.5, 1.0], np.float32))
    scene.ngeom += 1


class HandTaskEnv(gym.Env):
    """Base class of the Allegro tasks (see the module docstring for actions and drops).

    Keyword Args:
        obj: object name or :class:`~torchrl_mpc.envs.objects.ObjectSpec` (``hex45`` by default).
        gap: reality-gap preset or :class:`~torchrl_mpc.envs.reality_gap.RealityGap` (``hardware-like``).
        hand: a :class:`HandInterface`; by default a :class:`MujocoPlant` built from ``obj``, ``gap``,
            ``physics_timestep``, ``clock`` and ``time_scale``.
        physics_timestep: the default plant's physics step (s): 0.002 for the "real world"; the
            twin's 0.005 for a simulator used to train sim-to-real policies.
        clock, time_scale: the default plant's clock (``"lockstep"`` or ``"wall"``) and, on the wall clock,
            how much faster than real time it runs (see :class:`MujocoPlant`). Every step reports
            ``deadline_missed`` (the command came after its tick), ``missed_ticks``, ``slipped_ticks`` (ticks of
            the clock a simulated plant on a busy machine never ran during the step), ``control_period``
            (simulated seconds the command's step covered: ``control_dt`` when on time) and ``tick_start``
            (when the reading was taken, float64 ``time.monotonic()``: a deadline-aware MPC's budget starts
            there) in its info.
        max_episode_steps: truncation horizon in control steps.
        drop_radius: see the drop rule.
        render_mode: ``None`` or ``"rgb_array"``.
        render_size: (height, width) of rendered frames, at most (480, 640), MuJoCo's offscreen buffer.
        render_camera: ``None``: a view framing the hand and the object from above the thumb's side, over a
            floor; or the name of a camera of the hand's MJCF (``"front"``, ``"side"``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    reward_scale = 20.0  # lambda_psi of the paper (also used for the heading progress)
    time_penalty = -0.3  # lambda_tau
    success_bonus = 200.0
    drop_penalty = -50.0
    obs_dim = ROTATION_OBS_DIM  # subclasses with extra observation entries override it
    direction = 1.0  # sign of psi: +1 counts rotation about the object's local +z as progress

    def __init__(
        self,
        *,
        obj: str | ObjectSpec = "hex45",
        gap: str | RealityGap = "hardware-like",
        hand: HandInterface | None = None,
        physics_timestep: float = 0.002,
        clock: str = "lockstep",
        time_scale: float = 1.0,
        max_episode_steps: int = 900,
        drop_radius: float = DROP_RADIUS,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (480, 640),
        render_camera: str | None = None,
    ):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if len(render_size) != 2 or not all(isinstance(n, (int, np.integer)) and n > 0 for n in render_size):
            raise ValueError(f"render_size must be (height, width) in pixels, got {render_size!r}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.hand = hand if hand is not None else MujocoPlant(obj, gap, timestep=physics_timestep, clock=clock,
                                                              time_scale=time_scale)
        self.render_mode = render_mode
        self.render_size = tuple(int(n) for n in render_size)
        self.render_camera = render_camera
        self.max_episode_steps = max_episode_steps
        self.drop_radius = drop_radius
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(16,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.obs_dim,), dtype=np.float32)
        self.drops = 0
        self._missed = 0  # ticks the last command missed (wall-clock plants)
        self._slipped_now = self._slipped_seen = 0  # ticks the plant never ran: in the last step, since built
        self._renderer = None
        self._closed = False
        self._ended: str | None = "no episode has started"  # why step() needs a reset first; None: running

    # -- action mapping -------------------------------------------------------------------------
    action_to_targets = staticmethod(action_to_targets)
    targets_to_action = staticmethod(targets_to_action)

    def _check_action(self, action) -> np.ndarray:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (16,):
            raise ValueError(f"action must have shape (16,) (one value in [-1, 1] per joint), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action contains non-finite values: {action}")
        return np.clip(action, -1.0, 1.0)

    # -- measurement ----------------------------------------------------------------------------
    def _read(self, command: np.ndarray) -> None:
        """Read the rig and update the measured state, finite-difference velocities included."""
        q = self.hand.read_joints()
        pos, quat = self.hand.read_object_pose()
        dt = self.hand.control_dt
        if self._prev_reading is None:
            qvel, linvel, angvel = np.zeros(16), np.zeros(3), np.zeros(3)
        else:
            q_prev, pos_prev, quat_prev = self._prev_reading
            qvel, linvel, angvel = (q - q_prev) / dt, (pos - pos_prev) / dt, angular_velocity(quat_prev, quat, dt)
        self._prev_reading = (q, pos, quat)
        self.measured = pack_measured_state(
            time=self.hand.time,
            joint_pos=q,
            joint_vel=qvel,
            object_pos=pos,
            object_quat=quat,
            object_linvel=linvel,
            object_angvel=angvel,
            last_command=command,
        )
        if self._quat_ref is None:  # psi is measured from the pose at reset
            self._quat_ref = quat
        twist = twist_angle(self._quat_ref, quat)
        # Unwrap: psi accumulates the wrapped change of the twist angle (|step| < pi at 10 Hz).
        delta = (twist - self._twist_prev + math.pi) % (2 * math.pi) - math.pi
        self._twist_prev = twist
        self.psi_prev, self.psi = self.psi, self.psi + self.direction * delta

    def _dropped(self) -> bool:
        pos = self._prev_reading[1]
        palm = self.hand.palm_center
        # object_lost: the driver says so whatever the pose reads (a simulated plant that diverged)
        return bool(self.hand.object_lost or pos[2] < palm[2] or np.linalg.norm(pos - palm) > self.drop_radius)

    def _observation(self) -> np.ndarray:
        q, pos, quat = self._prev_reading
        m = self.measured
        return np.concatenate(
            [
                q,
                pos - self.hand.palm_center,
                quat,
                [self.psi, self.psi_prev],
                m[MEASURED_STATE_LAYOUT["joint_vel"]],
                m[MEASURED_STATE_LAYOUT["object_linvel"]],
                self.prev_action,
            ]
        ).astype(np.float32)

    # -- gymnasium API --------------------------------------------------------------------------

    def _check_open(self, call: str) -> None:
        if self._closed:
            raise RuntimeError(f"{type(self).__name__}.{call}() after close(): the env is closed; make a new one")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._check_open("reset")
        super().reset(seed=seed)
        if seed is not None and isinstance(self.hand, MujocoPlant):
            self.hand.seed(seed)
        self.hand.reset(HOME_QPOS)
        self.steps = 0
        self.psi = self.psi_prev = 0.0
        self._twist_prev = 0.0
        self._quat_ref = None
        self._prev_reading = None
        self.prev_action = self.targets_to_action(HOME_QPOS)
        self._read(HOME_QPOS)
        self._reset_task()
        self._missed = self._slipped_now = 0
        self._slipped_seen = self.hand.slipped_ticks
        self._ended = None
        return self._task_observation(), self._info(dropped=False, success=False)

    def step(self, action):
        self._check_open("step")
        if self._ended is not None:
            raise RuntimeError(f"{type(self).__name__}.step() without reset(): {self._ended}; call reset() to "
                               "start the next episode")
        action = self._check_action(action)
        targets = self.action_to_targets(action)
        self.hand.send_joint_targets(targets)
        self.hand.wait_for_next_tick()
        self._missed = self.hand.missed_ticks
        slipped = self.hand.slipped_ticks  # the hand's count since it was built: this step's are the increase
        self._slipped_now, self._slipped_seen = slipped - self._slipped_seen, slipped
        self.steps += 1
        self._read(targets)
        self.prev_action = action  # the observation carries the action just executed
        dropped = self._dropped()
        reward, success, terminated = self._task_reward()
        if dropped:
            reward, terminated = self.drop_penalty, True
            self.drops += 1
        truncated = not terminated and self.steps >= self.max_episode_steps
        if terminated or truncated:
            why = "dropped" if dropped else "succeeded" if success else "terminated"
            self._ended = (f"the episode {why} at step {self.steps}" if terminated else
                           f"the episode was truncated at max_episode_steps={self.max_episode_steps}")
        return (
            self._task_observation(),
            float(reward),
            bool(terminated),
            bool(truncated),
            self._info(dropped=dropped, success=success),
        )

    def _info(self, *, dropped: bool, success: bool) -> dict:
        # gymnasium info -> TorchRL keys through GymWrapper's info reader: numpy values only.
        return {
            MEASURED_STATE_KEY: self.measured.astype(np.float32),
            "psi": np.array(self.psi, dtype=np.float32),
            "dropped": np.array(dropped),
            "success": np.array(success),
            "drops": np.array(self.drops, dtype=np.int64),
            "deadline_missed": np.array(self._missed > 0),
            "missed_ticks": np.array(self._missed, dtype=np.int64),
            "slipped_ticks": np.array(self._slipped_now, dtype=np.int64),
            "control_period": np.array((self._missed + 1) * self.hand.control_dt, dtype=np.float32),
            # When this reading was taken (time.monotonic(), float64): the next command's tick runs from here,
            # so a deadline-aware MPC (MPCPolicy(deadline_s=...)) counts its budget from it.
            "tick_start": np.array(self.hand.tick_start, dtype=np.float64),
            "episode_step": np.array(self.steps, dtype=np.int64),
            # Simulation ground truth for drop analysis (the episode's reality-gap draw, contacts with the
            # object); no controller reads them: the MPC sees the measured state, the policy its observation.
            **self._ground_truth(),
            **self._task_info(),
        }

    def _ground_truth(self) -> dict:
        sample = getattr(self.hand, "sample", None)
        gap = np.zeros(len(GAP_FIELDS), dtype=np.float32)
        if sample is not None:
            gap[:] = [float(getattr(sample, k)) for k in GAP_FIELDS]
        contacts = self.hand.object_contacts() if hasattr(self.hand, "object_contacts") else (0, 0)
        return {"gap_draw": gap, "object_contacts": np.array(contacts, dtype=np.int64)}

    # -- subclass hooks -------------------------------------------------------------------------
    def _reset_task(self) -> None:
        pass

    def _task_observation(self) -> np.ndarray:
        return self._observation()

    def _task_reward(self) -> tuple[float, bool, bool]:
        raise NotImplementedError

    def _task_info(self) -> dict:
        return {}

    # -- rendering ------------------------------------------------------------------------------
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if not isinstance(self.hand, MujocoPlant):
            raise RuntimeError("rendering needs the MuJoCo plant (a real rig has cameras of its own)")
        import mujoco

        model = self.hand.model
        if self._renderer is None or self._renderer_model is not model:
            if self._renderer is not None:
                self._renderer.close()
            if self.render_camera is not None and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA,
                                                                     self.render_camera) < 0:
                cameras = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"render_camera={self.render_camera!r} is not a camera of the model: use None "
                                 f"(the default view) or one of {cameras}")
            self._renderer = mujoco.Renderer(model, *self.render_size)
            self._renderer_model = model
        renderer = self._renderer
        renderer.update_scene(self.hand.data, camera=self.render_camera or _default_view())
        _add_floor(renderer.scene)
        # Software GL (EGL on a CPU-only machine) spends most of a frame's time on shadow passes: none, so that
        # a minute of video does not slow the evaluation down by minutes.
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        return renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._closed = True

