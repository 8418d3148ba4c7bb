"""The hardware seam: what task code may ask of a hand rig, and the MuJoCo plant that provides it.

Task code (:mod:`torchrl_mpc.envs.task`) only calls :class:`HandInterface`. A real Allegro rig
implements the same five methods with its drivers; the :class:`MujocoPlant` implements them with a
perturbed MuJoCo model (the reality gap of :mod:`torchrl_mpc.envs.reality_gap`).
"""
from __future__ import annotations

import abc
import collections
import math
import time
import warnings

import mujoco
import numpy as np

from torchrl_mpc.envs.instability import divergences
from torchrl_mpc.envs.objects import ObjectSpec, get_object
from torchrl_mpc.envs.reality_gap import NOMINAL_PARAMS, GapSample, RealityGap, get_preset
from torchrl_mpc.envs.rotations import quat_from_axis_angle, quat_mul
from torchrl_mpc.envs.scene import HOME_QPOS, SceneIndex, build_scene, object_rest_pose, scale_dynamics

__all__ = ["HandInterface", "MujocoPlant", "CONTROL_DT", "CLOCKS"]

#: How a plant's physics advances: ``lockstep`` (one tick per command: the world waits for the
#: controller; deterministic) or ``wall`` (ticks of a monotonic clock: the world does not wait).
CLOCKS = ("lockstep", "wall")

CONTROL_DT = 0.1  # 10 Hz joint-position control, as on the paper's rig


class HandInterface(abc.ABC):
    """What a hand rig must provide to run the tasks, the MPC and the learned policy.

    A real driver (Allegro CAN/ROS driver + motion-capture client) must provide:

    * :meth:`reset` - bring the hand to ``home`` joint targets and have the object placed in the palm
      (by an operator or a reset routine); return when the object is at rest.
    * :meth:`send_joint_targets` - 16 joint position targets (rad, ``JOINT_NAMES`` order) to the on-board PD.
    * :meth:`wait_for_next_tick` - block until the next 10 Hz control tick (the plant advances physics).
    * :meth:`read_joints` - the 16 encoder positions (rad).
    * :meth:`read_object_pose` - the object pose from motion capture: position (m, rig frame) and
      orientation (unit quaternion w, x, y, z) of the object's frame, whose local z is the primary axis.

    Plus :attr:`palm_center` (the palm's inner-face centre in the rig frame, from calibration) and
    :attr:`time` (seconds since reset, from the rig clock). A driver whose ticks run on their own clock
    also reports :attr:`missed_ticks`: how many ticks passed, with the previous targets held, before the
    last command arrived (0 for a command on time), and :attr:`tick_start`: when the current reading was
    taken, on ``time.monotonic()``, from which the next command's tick runs (a deadline-aware controller
    counts its budget from there). A simulated plant on the wall clock may also fall behind it on a busy
    machine: :attr:`slipped_ticks` counts the ticks it never simulated (0 for a real rig: its world never waits).
    """

    control_dt: float = CONTROL_DT

    @property
    def missed_ticks(self) -> int:
        """Ticks the last command missed (its targets applied that many ticks late); 0 in lockstep."""
        return 0

    @property
    def tick_start(self) -> float:
        """``time.monotonic()`` when the current reading was taken (default: now, for a driver that does not say)."""
        return time.monotonic()

    @property
    def slipped_ticks(self) -> int:
        """Ticks of the clock the world never ran, since construction: 0 for a real rig."""
        return 0

    @property
    def object_lost(self) -> bool:
        """Whether the driver knows the object is gone this episode whatever its pose reads (a simulated plant whose
        physics diverged); the task then ends the episode as a drop. False by default: a rig's drop is its pose."""
        return False

    @abc.abstractmethod
    def reset(self, home: np.ndarray) -> None: ...

    @abc.abstractmethod
    def send_joint_targets(self, targets: np.ndarray) -> None: ...

    @abc.abstractmethod
    def wait_for_next_tick(self) -> None: ...

    @abc.abstractmethod
    def read_joints(self) -> np.ndarray: ...

    @abc.abstractmethod
    def read_object_pose(self) -> tuple[np.ndarray, np.ndarray]: ...

    @property
    @abc.abstractmethod
    def palm_center(self) -> np.ndarray: ...

    @property
    @abc.abstractmethod
    def time(self) -> float: ...


class MujocoPlant(HandInterface):
    """The "real world": a 2 ms MuJoCo hand whose parameters are drawn from a reality gap each reset.

    Args:
        obj: object name or :class:`ObjectSpec`.
        gap: a :class:`RealityGap` or preset name (``"hardware-like"`` by default, ``"nominal"``).
        seed: seeds the gap draws and the sensor noise.

    Keyword Args:
        timestep: physics step (s); 0.002 by default, 50 substeps per 10 Hz control step.
        settle_s: seconds the object is left to come to rest after placement in :meth:`reset`.
        clock: ``"lockstep"`` (default: each :meth:`wait_for_next_tick` advances one tick, however long
            the controller took; deterministic) or ``"wall"``: ticks follow a monotonic clock, one every
            ``control_dt / time_scale`` wall seconds from the first command after :meth:`reset` (a rig holds
            its home pose until its controller starts), as a rig's do. A command
            must arrive within the tick that follows the reading it was computed from; one that arrives
            later finds the ticks in between already run with the previous targets held (the on-board PD
            keeps tracking them) and takes effect from the tick it arrives in. :attr:`missed_ticks` says how
            many ticks the last command missed; :meth:`wait_for_next_tick` blocks until the tick ends.
        time_scale: wall-clock mode only: how much faster than real time the world runs (1 = real time;
            4 gives 25 ms ticks, so that long experiments fit a small machine). Must be > 0.
        max_catch_up_ticks: wall-clock mode only: the most missed ticks one command's arrival simulates (50 by
            default, 5 s of the world at ``time_scale`` 1). A real world runs its missed ticks for free; this
            one computes them, and on a machine too busy to simulate a tick within a tick the catch-up of each
            command would last longer than the last one's, without end. Past the cap the simulated world falls
            behind the clock instead: :attr:`missed_ticks` counts the ticks it ran (at most the cap),
            :attr:`slipped_ticks` those it never ran, with one warning.

    The simulator state is hidden from task code on purpose; :meth:`sim_state` exposes it for debugging.

    Examples:
        >>> plant = MujocoPlant("hex45", gap="nominal", seed=0)
        >>> plant.reset(HOME_QPOS)
        >>> plant.send_joint_targets(HOME_QPOS); plant.wait_for_next_tick()
        >>> plant.read_joints().shape, round(plant.time, 3)
        ((16,), 0.1)
    """

    def __init__(
        self,
        obj: str | ObjectSpec = "hex45",
        gap: str | RealityGap = "hardware-like",
        seed: int | None = None,
        *,
        timestep: float = 0.002,
        settle_s: float = 0.5,
        clock: str = "lockstep",
        time_scale: float = 1.0,
        max_catch_up_ticks: int = 50,
    ):
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        if not isinstance(time_scale, (int, float)) or isinstance(time_scale, bool) or not time_scale > 0:
            raise ValueError(f"time_scale must be a number > 0 (1 = real time), got {time_scale!r}")
        self.clock, self.time_scale = clock, float(time_scale)
        self.tick_wall_s = self.control_dt / self.time_scale  # wall seconds per tick (wall clock)
        if not isinstance(max_catch_up_ticks, int) or isinstance(max_catch_up_ticks, bool) or max_catch_up_ticks < 1:
            raise ValueError(f"max_catch_up_ticks must be an integer >= 1, got {max_catch_up_ticks!r}")
        self.max_catch_up_ticks = max_catch_up_ticks
        self._slipped = 0  # ticks of the wall clock the simulated world never ran (since construction)
        self.divergences = 0  # episodes whose physics blew up (MuJoCo reset them), since construction
        self._lost = False
        self._boundary = 0.0  # monotonic time at which the last completed tick ended
        self._missed = 0
        self.object = get_object(obj)
        self.gap = get_preset(gap)
        self.timestep = timestep
        self.settle_s = settle_s
        self.n_substeps = int(round(self.control_dt / timestep))
        if self.n_substeps < 1 or abs(self.n_substeps * timestep - self.control_dt) > 1e-9:
            raise ValueError(f"timestep {timestep} must divide the control period {self.control_dt}")
        self.rng = np.random.default_rng(seed)
        self.sample: GapSample | None = None
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._pending: collections.deque = collections.deque()
        self._t0 = 0.0

    def seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    # -- model construction -------------------------------------------------------------------
    def _build(self, sample: GapSample) -> None:
        obj = self.object.scaled(sample.size_scale)
        model = build_scene(
            obj,
            timestep=self.timestep,
            object_friction=sample.object_friction,
            fingertip_friction=sample.fingertip_friction,
            hand_friction=sample.hand_friction,
            hand_model=self.gap.model,
        )
        idx = SceneIndex.from_model(model)
        # The gap's mass is for the nominal object; other objects keep their own nominal mass ratio.
        scale_dynamics(model, idx, object_mass=sample.object_mass * self.object.mass / NOMINAL_PARAMS["object_mass"],
                       gain_scale=sample.gain_scale, damping_scale=sample.damping_scale)
        self.model, self.index = model, idx
        self.data = mujoco.MjData(model)
        self._tip_geoms = np.array([g for g in range(model.ngeom) if (model.geom(g).name or "").endswith("_tip")])

    # -- HandInterface ------------------------------------------------------------------------
    def reset(self, home: np.ndarray = HOME_QPOS) -> None:
        self.sample = self.gap.sample(self.rng)
        self._build(self.sample)
        m, d, idx = self.model, self.data, self.index
        d.qpos[idx.joint_qpos] = home
        mujoco.mj_forward(m, d)  # site poses for the placement
        palm_z = d.site_xpos[idx.palm_site][2]
        pos, quat = object_rest_pose(self.object.scaled(self.sample.size_scale), palm_z, self.sample.init_y_offset)
        d.qpos[idx.object_qpos : idx.object_qpos + 3] = pos
        d.qpos[idx.object_qpos + 3 : idx.object_qpos + 7] = quat
        d.ctrl[:] = home
        mujoco.mj_step(m, d, nstep=max(1, int(round(self.settle_s / self.timestep))))
        self._t0 = d.time
        self._lost = divergences(d) > 0  # a placement that blew up while settling (the data is fresh each reset)
        self._pending = collections.deque([np.array(home, dtype=float)] * self.sample.latency_steps)
        self._missed = 0
        # The wall clock's tick 0 starts with the controller's first command: a rig holds its home pose
        # (and the object rests) until the controller starts, so the time a run takes to start its
        # control loop after a reset (spawning workers, a first evaluation) is no missed tick.
        self._boundary = None
        self._read_at = time.monotonic()

    def send_joint_targets(self, targets: np.ndarray) -> None:
        if self.clock == "wall" and self._boundary is None:
            self._boundary = time.monotonic()
        elif self.clock == "wall":
            # Ticks that ended while the controller was still computing ran with the previous targets.
            late = time.monotonic() - self._boundary
            passed = max(0, math.floor(late / self.tick_wall_s))  # ticks of the clock the command came after
            # missed_ticks is what the world ran with the previous targets held (what a recording replays and
            # the step's control period covers); past the cap the rest never ran at all.
            self._missed = min(passed, self.max_catch_up_ticks)
            for _ in range(self._missed):
                self._tick()
            if self._missed < passed:
                if not self._slipped:
                    warnings.warn(f"the simulated plant could not keep up with the wall clock: a command came "
                                  f"{passed} ticks late and only {self._missed} were simulated (the world fell "
                                  f"behind the clock; slipped_ticks counts it): the machine is too busy for "
                                  f"time_scale {self.time_scale:g}", RuntimeWarning, stacklevel=2)
                self._slipped += passed - self._missed
            self._boundary += passed * self.tick_wall_s
        self._pending.append(np.array(targets, dtype=float))

    def _tick(self) -> None:
        # The servos track the command sent `latency_steps` ticks ago (or keep the last one if none came).
        if len(self._pending) > self.sample.latency_steps:
            self.data.ctrl[:] = self._pending.popleft()
        at = self.time
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        if not self._lost and divergences(self.data):
            # MuJoCo reset the diverged state to the model's defaults, the object back in place: on a rig it would be
            # gone, so the episode ends as a drop (object_lost) instead of handing the controller a free rescue.
            self._lost = True
            self.divergences += 1
            if self.divergences == 1:
                warnings.warn(f"the simulated plant's physics diverged (MuJoCo reset its state) at {at:.2f} s "
                              f"into the episode, gap draw {self.sample}: the episode ends as a drop; "
                              "MujocoPlant.divergences counts them", RuntimeWarning, stacklevel=3)

    def wait_for_next_tick(self) -> None:
        self._tick()
        if self.clock == "wall":
            # The reading of this tick exists only once the tick is over on the clock.
            self._boundary = (time.monotonic() if self._boundary is None else self._boundary) + self.tick_wall_s
            delay = self._boundary - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        self._read_at = time.monotonic() if self._boundary is None else self._boundary

    @property
    def missed_ticks(self) -> int:
        return self._missed

    @property
    def slipped_ticks(self) -> int:
        return self._slipped

    @property
    def object_lost(self) -> bool:
        return self._lost

    @property
    def tick_start(self) -> float:
        """When the current reading was taken: the tick's boundary on the wall clock, the reading's return in
        lockstep (where no tick runs on a clock, the budget counts from the reading)."""
        return self._read_at

    def object_contacts(self) -> tuple[int, int]:
        """(fingertips, other hand geoms) touching the object now: simulation ground truth for analysis
        (drop logs), not a rig measurement; no controller reads it."""
        n, obj = self.data.ncon, self.index.object_geom
        geom1, geom2 = self.data.contact.geom1[:n], self.data.contact.geom2[:n]
        other = np.concatenate([geom2[geom1 == obj], geom1[geom2 == obj]])  # what touches the object
        tip = np.isin(other, self._tip_geoms)
        tips = int(tip.sum())
        hand = int((~tip & (self.model.geom_bodyid[other] != 0)).sum())  # a hand body, not the world
        return tips, hand

    def read_joints(self) -> np.ndarray:
        q = self.data.qpos[self.index.joint_qpos]  # fancy indexing: already a copy
        if self.sample.joint_pos_noise:
            q += self.rng.normal(0.0, self.sample.joint_pos_noise, size=q.shape)
        return q

    def read_object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.index.object_qpos
        pos = self.data.qpos[a : a + 3].copy()
        quat = self.data.qpos[a + 3 : a + 7].copy()
        if self.sample.object_pos_noise:
            pos += self.rng.normal(0.0, self.sample.object_pos_noise, size=3)
        if self.sample.object_rot_noise:
            quat = quat_mul(quat_from_axis_angle(self.rng.normal(0.0, self.sample.object_rot_noise, size=3)), quat)
        return pos, quat / np.linalg.norm(quat)

    @property
    def palm_center(self) -> np.ndarray:
        return self.data.site_xpos[self.index.palm_site].copy()

    @property
    def time(self) -> float:
        return float(self.data.time - self._t0)

    # -- debugging only -----------------------------------------------------------------------
    def sim_state(self) -> np.ndarray:
        """The full physics state (``mjSTATE_FULLPHYSICS``): hidden from tasks, for debugging and tests."""
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state
