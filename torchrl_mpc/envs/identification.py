"""Fitting a hand's joint parameters to a recording of it: the identification a lab runs on its own rig.

:func:`identify` replays the joint targets of a :class:`~torchrl_mpc.envs.recording.HandRecording` open loop on a
MuJoCo model of the hand (the twin's MJCF with candidate parameters) and searches the parameters that make the
replayed joint positions match the recorded ones: the position-gain scale and damping scale (what
:func:`~torchrl_mpc.envs.scene.scale_dynamics` scales, as the plant's gap and the twin's ``params`` do) and the
armature and dry joint friction (what :class:`~torchrl_mpc.envs.scene.HandModel` sets). Those four govern how a
joint tracks its target; the object is left out of the replay by default, because an object replayed open loop
drifts away from where the real one went within a second, and its contacts would then push the fingers where the
recording's did not. Record the excitation with the hand empty, or with fingers clear of the object; where they
do touch it, ``keep_object=True`` starts the object where the recording does, and is right for a second or so.

The search is a bounded Nelder-Mead (derivative free: the replay has contact and friction discontinuities) in
the unit cube of the bounds, with one restart; every candidate costs one replay. The result says how much the
error rises when each parameter moves by +-20 % from the fit: the parameters whose error rises most are the
ones the recording pins down, and the ones a lab should identify first.

:func:`excitation_targets` makes an excitation to record: joint targets stepping at random around ``home``.

Examples:
    >>> from torchrl_mpc.envs.hardware import MujocoPlant
    >>> from torchrl_mpc.envs.reality_gap import RealityGap
    >>> plant = MujocoPlant("hex45", gap=RealityGap(gain_scale=(0.8, 0.8)), seed=0)
    >>> recording = record_excitation(plant, excitation_targets(20, seed=0))
    >>> fit = identify(recording, params=("gain_scale",), max_evals=12)
    >>> fit.error_fit < fit.error_initial, abs(fit.fitted["gain_scale"] - 0.8) < 0.1
    (True, True)
"""
from __future__ import annotations

import collections
import dataclasses
from typing import Iterable, Mapping

import mujoco
import numpy as np

from torchrl_mpc.envs.hardware import HandInterface
from torchrl_mpc.envs.instability import divergences
from torchrl_mpc.envs.objects import ObjectSpec
from torchrl_mpc.envs.recording import HandRecorder, HandRecording
from torchrl_mpc.envs.scene import HOME_QPOS, JOINT_NAMES, HandModel, SceneIndex, build_scene, joint_limits, \
    scale_dynamics

__all__ = ["identify", "Identification", "IDENTIFIABLE", "excitation_targets", "record_excitation", "MIN_TICKS"]

#: The parameters :func:`identify` can fit, with their default search bounds.
IDENTIFIABLE: dict[str, tuple[float, float]] = {
    "gain_scale": (0.3, 3.0),  # x the MJCF's position gain (kp 3 N m/rad)
    "damping_scale": (0.3, 3.0),  # x the MJCF's joint damping
    "armature": (0.0, 0.005),  # kg m^2, every hand joint
    "frictionloss": (0.0, 0.1),  # N m, every hand joint
}
# What a bound may be at all (beyond: a typo, or a model MuJoCo cannot step).
_PHYSICAL = {"gain_scale": (0.1, 10.0), "damping_scale": (0.1, 10.0), "armature": (0.0, 1.0), "frictionloss": (0.0, 1.0)}
#: Fewer commands than this cannot separate four parameters from the noise.
MIN_TICKS = 20
_MAX_LATENCY_STEPS = 3


@dataclasses.dataclass(frozen=True)
class Identification:
    """What :func:`identify` found.

    Attributes:
        fitted: the fitted value of each identified parameter.
        initial: where the search started (the MJCF's values unless ``initial=`` said otherwise).
        error_initial, error_fit: RMS joint-position error (rad) of the replay against the recording, at
            ``initial`` and at ``fitted``.
        sensitivity: per parameter, the values 20 % below and above the fit (``value_minus``, ``value_plus``) and
            the error there (``error_minus``, ``error_plus``), the others held at the fit; ``rise`` (rad) is the
            mean of the two errors minus ``error_fit``.
        per_joint_error: RMS error (rad) of each joint at the fit, ``JOINT_NAMES`` order.
        evaluations: replays the search ran.
    """

    fitted: dict
    initial: dict
    error_initial: float
    error_fit: float
    sensitivity: dict
    per_joint_error: dict
    evaluations: int

    @property
    def ranking(self) -> list[str]:
        """The parameters, most sensitive first: the order in which to identify them."""
        return sorted(self.sensitivity, key=lambda name: -self.sensitivity[name]["rise"])

    def twin_params(self) -> dict:
        """The fitted scales as :class:`~torchrl_mpc.envs.twin.DigitalTwin` ``params``."""
        return {k: v for k, v in self.fitted.items() if k in ("gain_scale", "damping_scale")}

    def hand_model(self, base: HandModel | None = None) -> HandModel:
        """``base`` (the hand's other known properties) with the fitted armature and joint friction."""
        fields = {k: v for k, v in self.fitted.items() if k in ("armature", "frictionloss")}
        return dataclasses.replace(base or HandModel(), **fields)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self) | {"ranking": self.ranking}


def excitation_targets(n_ticks: int, *, amplitude: float = 0.25, hold: tuple[int, int] = (2, 6), seed: int = 0,
                       home: np.ndarray = HOME_QPOS) -> np.ndarray:
    """``(n_ticks, 16)`` joint targets that step at random around ``home``, for a recording to identify from.

    Each joint holds a target drawn uniformly within ``home +- amplitude`` (rad, clipped to the joint limits) for
    ``hold`` ticks (a uniform integer range), then steps to the next: steps excite the transient that the damping
    and armature shape, holds show the steady state that the gain and joint friction set.

    Examples:
        >>> targets = excitation_targets(30, seed=1)
        >>> targets.shape, bool(np.abs(targets - HOME_QPOS).max() <= 0.25)
        ((30, 16), True)
    """
    if not isinstance(n_ticks, int) or n_ticks < 1:
        raise ValueError(f"excitation_targets n_ticks must be an int >= 1, got {n_ticks!r}")
    if not 0 < amplitude <= 1.0:
        raise ValueError(f"excitation_targets amplitude must be in (0, 1] rad, got {amplitude!r}")
    if not (len(hold) == 2 and 1 <= hold[0] <= hold[1]):
        raise ValueError(f"excitation_targets hold must be (low, high) ticks with 1 <= low <= high, got {hold!r}")
    rng = np.random.default_rng(seed)
    home = np.asarray(home, dtype=np.float64)
    low, high = joint_limits()
    targets = np.empty((n_ticks, len(home)))
    for j in range(len(home)):
        t = 0
        while t < n_ticks:
            length = int(rng.integers(hold[0], hold[1] + 1))
            targets[t : t + length, j] = home[j] + rng.uniform(-amplitude, amplitude)
            t += length
    return np.clip(targets, low, high)


def record_excitation(hand: HandInterface, targets: np.ndarray, *, home: np.ndarray = HOME_QPOS,
                      meta: dict | None = None) -> HandRecording:
    """Reset ``hand`` to ``home``, send ``targets`` one per tick, and return the recording.

    On a real rig, stay with the hand while it runs: the targets are sent as they are.
    """
    recorder = HandRecorder(hand, meta=dict(meta or {}, excitation="record_excitation"))
    recorder.reset(home)
    for target in np.asarray(targets, dtype=np.float64):
        recorder.read_joints()
        recorder.send_joint_targets(target)
        recorder.wait_for_next_tick()
    return recorder.recording()


class _Replay:
    """Replays a recording's commands on the hand model with given parameters; the error against the readings."""

    def __init__(self, recording: HandRecording, *, obj: str | ObjectSpec, hand_model: HandModel, timestep: float,
                 latency_steps: int, keep_object: bool):
        self.recording, self.obj, self.base = recording, obj, hand_model
        self.timestep, self.latency, self.keep_object = timestep, latency_steps, keep_object
        self.n_substeps = int(round(recording.control_dt / timestep))

    def model(self, values: Mapping[str, float]) -> tuple[mujoco.MjModel, SceneIndex]:
        fields = {k: float(v) for k, v in values.items() if k in ("armature", "frictionloss")}
        model = build_scene(self.obj, timestep=self.timestep, hand_model=dataclasses.replace(self.base, **fields))
        index = SceneIndex.from_model(model)
        scale_dynamics(model, index, object_mass=float(model.body_mass[index.object_body]),
                       gain_scale=float(values.get("gain_scale", 1.0)),
                       damping_scale=float(values.get("damping_scale", 1.0)))
        if not self.keep_object:
            # Out of the replay: it touches nothing and floats (no gravity), costing next to no physics.
            model.geom_contype[index.object_geom] = model.geom_conaffinity[index.object_geom] = 0
            model.body_gravcomp[index.object_body] = 1.0
        return model, index

    def predict(self, values: Mapping[str, float]) -> list[np.ndarray]:
        """Replayed joint positions, ``(T + 1, J)`` per episode (row 0: the recorded start)."""
        model, idx = self.model(values)
        data = mujoco.MjData(model)
        out = []
        for ep in self.recording.episodes:
            mujoco.mj_resetData(model, data)
            data.qpos[idx.joint_qpos] = ep["joint_pos"][0]
            a = idx.object_qpos
            data.qpos[a : a + 3], data.qpos[a + 3 : a + 7] = ep["object_pos"][0], ep["object_quat"][0]
            data.ctrl[:] = ep["home"]
            # The rig's command pipeline, as MujocoPlant runs it: `latency` commands in flight, ticks a command
            # missed run with the previous targets, a tick without a command keeps what the servos track.
            pending = collections.deque([ep["home"]] * self.latency)

            def tick(pending=pending):
                if len(pending) > self.latency:
                    data.ctrl[:] = pending.popleft()
                mujoco.mj_step(model, data, nstep=self.n_substeps)

            q = [ep["joint_pos"][0]]
            for target, sent, missed in zip(ep["joint_targets"], ep["sent"], ep["missed_ticks"]):
                for _ in range(int(missed)):
                    tick()
                if sent:
                    pending.append(target)
                tick()
                q.append(data.qpos[idx.joint_qpos].copy())
            # A diverged replay was reset by MuJoCo to finite defaults: its joints say nothing about these values.
            out.append(np.full((len(q), len(q[0])), np.nan) if divergences(data) else np.array(q))
        return out

    def errors(self, values: Mapping[str, float]) -> np.ndarray:
        """Squared error summed per joint over every replayed reading, and the reading count (last entry)."""
        sq = np.zeros(self.recording.n_joints)
        count = 0
        for pred, ep in zip(self.predict(values), self.recording.episodes):
            diff = pred[1:] - ep["joint_pos"][1:]
            sq += (diff**2).sum(axis=0) if np.all(np.isfinite(diff)) else np.inf
            count += len(diff)
        return np.append(sq, count)

    def rms(self, values: Mapping[str, float]) -> float:
        e = self.errors(values)
        return float(np.sqrt(e[:-1].sum() / (e[-1] * (len(e) - 1))))


def _nelder_mead(f, x0: np.ndarray, *, step: float, max_evals: int, xtol: float = 1e-3) -> tuple[np.ndarray, float]:
    """Minimise ``f`` over the unit cube (points clipped into it) from ``x0``; at most ``max_evals`` calls."""
    n = len(x0)
    evals = 0

    def call(x):
        nonlocal evals
        evals += 1
        return f(np.clip(x, 0.0, 1.0))

    simplex = [np.clip(x0, 0, 1)]
    for i in range(n):
        x = simplex[0].copy()
        x[i] = x[i] + step if x[i] + step <= 1.0 else x[i] - step
        simplex.append(x)
    values = [call(x) for x in simplex]
    while evals < max_evals:
        order = np.argsort(values)
        simplex, values = [simplex[i] for i in order], [values[i] for i in order]
        if max(np.abs(x - simplex[0]).max() for x in simplex[1:]) < xtol:
            break
        centre = np.mean(simplex[:-1], axis=0)
        reflected = np.clip(centre + (centre - simplex[-1]), 0, 1)
        fr = call(reflected)
        if fr < values[0]:
            expanded = np.clip(centre + 2.0 * (centre - simplex[-1]), 0, 1)
            fe = call(expanded)
            simplex[-1], values[-1] = (expanded, fe) if fe < fr else (reflected, fr)
        elif fr < values[-2]:
            simplex[-1], values[-1] = reflected, fr
        else:
            inside = fr >= values[-1]
            contracted = centre + 0.5 * ((simplex[-1] if inside else reflected) - centre)
            fc = call(contracted)
            if fc < min(fr, values[-1]):
                simplex[-1], values[-1] = contracted, fc
            else:  # shrink towards the best
                for i in range(1, n + 1):
                    simplex[i] = simplex[0] + 0.5 * (simplex[i] - simplex[0])
                    values[i] = call(simplex[i])
    best = int(np.argmin(values))
    return np.clip(simplex[best], 0, 1), float(values[best])


def identify(
    recording: HandRecording,
    *,
    params: Iterable[str] = ("gain_scale", "damping_scale", "armature", "frictionloss"),
    bounds: Mapping[str, tuple[float, float]] | None = None,
    initial: Mapping[str, float] | None = None,
    hand_model: HandModel | None = None,
    obj: str | ObjectSpec = "hex45",
    timestep: float = 0.002,
    latency_steps: int = 0,
    keep_object: bool = False,
    max_evals: int = 150,
) -> Identification:
    """Fit hand parameters so that replaying ``recording``'s joint targets reproduces its joint positions.

    Args:
        recording: a :class:`~torchrl_mpc.envs.recording.HandRecording` of at least :data:`MIN_TICKS` commands
            on a 16-joint hand.

    Keyword Args:
        params: which of :data:`IDENTIFIABLE` to fit; the others stay at ``hand_model``'s value (or the MJCF's).
        bounds: ``{name: (low, high)}`` search bounds overriding :data:`IDENTIFIABLE`'s.
        initial: where to start (default: gain and damping scale 1, armature and joint friction as in
            ``hand_model`` or the MJCF): the reference the error before is measured at.
        hand_model: what is known of the hand and not fitted (friction cone, impratio, torque caps: for a plant,
            its preset's ``model``; for a rig, e.g. ``HandModel(torque_limits=V4_TORQUE_LIMITS)``).
        obj: the object of the scene (only replayed with ``keep_object``).
        timestep: physics step of the replay (s); the plant's 2 ms by default. It must divide the control period.
        latency_steps: control ticks between a command and the servos acting on it, as the rig has them.
        keep_object: replay with the object in the hand, starting at the recorded pose (see the module notes).
        max_evals: replays the search may run (the sensitivity's ``2 * len(params)`` and the error at the
            start come on top).

    Returns:
        an :class:`Identification`.
    """
    if not isinstance(recording, HandRecording):
        raise TypeError(f"identify needs a HandRecording (HandRecording.load(path)), got {type(recording).__name__}")
    if recording.n_joints != len(JOINT_NAMES):
        raise ValueError(f"identify: the recording has {recording.n_joints} joints; the hand model has "
                         f"{len(JOINT_NAMES)} ({', '.join(JOINT_NAMES)})")
    if recording.n_ticks < MIN_TICKS:
        raise ValueError(f"identify: the recording holds {recording.n_ticks} commands; at least {MIN_TICKS} are "
                         f"needed ({MIN_TICKS * recording.control_dt:g} s at its control period) to fit anything")
    if isinstance(params, str):
        params = (params,)
    params = tuple(params)
    unknown = [p for p in params if p not in IDENTIFIABLE]
    if not params or unknown or len(set(params)) != len(params):
        raise ValueError(f"identify params={params!r} is invalid: need distinct names among {sorted(IDENTIFIABLE)}"
                         + (f" ({unknown} unknown)" if unknown else ""))
    for name, arg in (("bounds", bounds), ("initial", initial)):
        stray = sorted(set(arg or {}) - set(params))
        if stray:
            raise ValueError(f"identify {name} names {stray}, which are not among params={list(params)}")
    box = {}
    for name in params:
        lo, hi = (bounds or {}).get(name, IDENTIFIABLE[name])
        p_lo, p_hi = _PHYSICAL[name]
        if not (p_lo <= lo < hi <= p_hi):
            raise ValueError(f"identify bounds[{name!r}]=({lo}, {hi}) is invalid: need low < high within "
                             f"[{p_lo}, {p_hi}]")
        box[name] = (float(lo), float(hi))
    hand_model = hand_model if hand_model is not None else HandModel()
    if not isinstance(hand_model, HandModel):
        raise TypeError(f"identify hand_model must be a HandModel or None, got {type(hand_model).__name__}")
    n_sub = recording.control_dt / timestep if timestep > 0 else 0.0
    if not (timestep > 0 and round(n_sub) >= 1 and abs(round(n_sub) - n_sub) < 1e-6):
        raise ValueError(f"identify timestep={timestep!r} must be > 0 and divide the recording's control period "
                         f"{recording.control_dt}")
    if not isinstance(latency_steps, int) or not 0 <= latency_steps <= _MAX_LATENCY_STEPS:
        raise ValueError(f"identify latency_steps must be an int in [0, {_MAX_LATENCY_STEPS}], got {latency_steps!r}")
    if not isinstance(max_evals, int) or max_evals < len(params) + 2:
        raise ValueError(f"identify max_evals must be an int >= {len(params) + 2} (a simplex), got {max_evals!r}")

    replay = _Replay(recording, obj=obj, hand_model=hand_model, timestep=timestep, latency_steps=latency_steps,
                     keep_object=keep_object)
    mjcf, _ = replay.model({})
    start = {"gain_scale": 1.0, "damping_scale": 1.0, "armature": float(mjcf.dof_armature[0]) if
             hand_model.armature is None else hand_model.armature,
             "frictionloss": float(mjcf.dof_frictionloss[0]) if hand_model.frictionloss is None else
             hand_model.frictionloss}
    start = {name: float((initial or {}).get(name, start[name])) for name in params}
    for name, value in start.items():
        if not box[name][0] <= value <= box[name][1]:
            raise ValueError(f"identify initial {name}={value} lies outside its bounds {box[name]}")

    lo, width = np.array([box[p][0] for p in params]), np.array([box[p][1] - box[p][0] for p in params])
    cache: dict[tuple, float] = {}

    def values_at(u: np.ndarray) -> dict:
        return {p: float(v) for p, v in zip(params, lo + u * width)}

    def cost(u: np.ndarray) -> float:
        key = tuple(np.round(u, 9))
        if key not in cache:
            cache[key] = replay.rms(values_at(u))
        return cache[key]

    u0 = (np.array([start[p] for p in params]) - lo) / width
    error_initial = replay.rms(start)
    u, err = _nelder_mead(cost, u0, step=0.2, max_evals=max_evals // 2)
    # A restart from the best point with a fresh, smaller simplex: Nelder-Mead can stall on a collapsed one.
    if max_evals - len(cache) >= len(params) + 2:
        u, err = _nelder_mead(cost, u, step=0.05, max_evals=max_evals - len(cache))
    fitted = values_at(u)

    sensitivity = {}
    for name in params:
        delta = 0.2 * abs(fitted[name]) if fitted[name] != 0 else 0.2 * (box[name][1] - box[name][0])
        minus = max(fitted[name] - delta, _PHYSICAL[name][0])
        plus = min(fitted[name] + delta, _PHYSICAL[name][1])
        e_minus, e_plus = replay.rms(fitted | {name: minus}), replay.rms(fitted | {name: plus})
        sensitivity[name] = dict(value_minus=minus, value_plus=plus, error_minus=e_minus, error_plus=e_plus,
                                 rise=0.5 * (e_minus + e_plus) - err)
    per_joint = replay.errors(fitted)
    per_joint = dict(zip(JOINT_NAMES, np.sqrt(per_joint[:-1] / per_joint[-1]).tolist()))
    return Identification(fitted=fitted, initial=start, error_initial=error_initial, error_fit=err,
                          sensitivity=sensitivity, per_joint_error=per_joint, evaluations=len(cache))
