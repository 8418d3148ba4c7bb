"""A live view of the plants: their steps streamed to a `rerun <https://rerun.io>`_ viewer or recording.

:func:`view_columns` turns a batch of one plant's steps (what a collector yields) into the arrays the view
shows, by entity: the hand's measured joint positions and its joint targets, the object's pose (motion
capture), who acted (``controller``: 0 the policy, 1 the MPC), the shield's interventions, the reward and,
where the task has them, the rotation ``psi`` and the drops. It needs nothing beyond numpy, so it is tested
everywhere.

:class:`LiveView` sends those columns to rerun (an optional extra: ``pip install -e '.[viewer]'``), one
``plant<i>/...`` subtree per plant on a ``plant_step`` timeline, with a text event each time the controller
in charge changes and each time the shield takes over. The hand itself is drawn in 3D from its MJCF model
(rerun's MJCF loader), posed at every step from the measured joint positions (rerun computes each joint's
transform), with the object's measured pose beside it. Its target is ``"spawn"`` (open a viewer window on
this machine), a ``rerun+http://...`` address (a viewer running elsewhere: ``rerun --serve-web`` or a desktop
viewer's address), or a file path (headless: write a recording, open it later with ``rerun FILE.rrd``).

The runners feed it every batch they collect (``AsyncRunner(viewer=LiveView(...))``,
``LockstepRunner(viewer=...)``, ``viewer=...`` on ``examples/rotation/train_async.py`` and ``train_online.py``):
the view follows the plants with the delay of one batch, from the learner's process, whichever backend runs
the plants. :class:`LiveViewTap`, appended to an env, sends each step as it happens instead (evaluation
episodes, ``viewer=...`` on ``examples/rotation/evaluate.py``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Transform

from torchrl_mpc.envs import MEASURED_STATE_KEY, PLANT_ID_KEY, unpack_measured_state
from torchrl_mpc.envs.scene import HAND_XML, JOINT_NAMES
from torchrl_mpc.keys import CONTROLLER_KEY, SHIELD_INTERVENED_KEY, WEIGHTS_VERSION_KEY, controller_label

__all__ = ["LiveView", "LiveViewTap", "view_columns"]

TIMELINE = "plant_step"
SHIELD_HOLD_KEY = "shield_hold"  # written by the SafetyShield: the step held the last command (modules/safety_shield.py)


def _numpy(batch: TensorDictBase, key, default=None):
    value = batch.get(key, None)
    if value is None:
        return default
    return value.detach().cpu().reshape(batch.numel(), -1).numpy().astype(np.float64)


def view_columns(batch: TensorDictBase) -> dict[str, np.ndarray]:
    """The live view's arrays for a batch of one plant's steps, by entity (rows: steps, in order).

    The poses are those measured after each step (``("next", "measured_state")``); the quaternion is given
    as ``x, y, z, w`` (rerun's order; the measured state holds ``w, x, y, z``). Entities the batch lacks
    (no shield, no ``psi``) are left out.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mpc.envs import MEASURED_STATE_DIM
        >>> state = torch.zeros(3, MEASURED_STATE_DIM)
        >>> state[:, 36] = 1.0  # object_quat w
        >>> batch = TensorDict({"controller": torch.tensor([0, 1, 1]),
        ...                     "next": {"measured_state": state, "reward": torch.ones(3, 1)}}, [3])
        >>> columns = view_columns(batch)
        >>> sorted(columns)
        ['controller', 'hand/joint_pos', 'hand/joint_target', 'object/quaternion_xyzw', 'object/translation', 'reward']
        >>> columns["hand/joint_pos"].shape, columns["object/quaternion_xyzw"][0].tolist()
        ((3, 16), [0.0, 0.0, 0.0, 1.0])
    """
    state = batch.get(("next", MEASURED_STATE_KEY), None)
    if state is None:
        state = batch.get(MEASURED_STATE_KEY)
    fields = unpack_measured_state(state.detach().cpu().reshape(batch.numel(), -1).numpy().astype(np.float64))
    quat = fields["object_quat"]
    out = {"hand/joint_pos": fields["joint_pos"], "hand/joint_target": fields["last_command"],
           "object/translation": fields["object_pos"], "object/quaternion_xyzw": quat[:, [1, 2, 3, 0]]}
    for entity, key in (("controller", CONTROLLER_KEY), ("shield/intervened", SHIELD_INTERVENED_KEY),
                        ("shield/hold", SHIELD_HOLD_KEY), ("reward", ("next", "reward")), ("rotation_rad", ("next", "psi")),
                        ("dropped", ("next", "dropped")), ("weights_version", WEIGHTS_VERSION_KEY)):
        value = _numpy(batch, key)
        if value is not None:
            out[entity] = value[:, 0]
    return out


class LiveView:
    """Streams the plants' steps to rerun: a viewer (``"spawn"``, ``"rerun+http://..."``) or a recording file.

    Args:
        target: ``"spawn"``, a ``rerun+http://`` address, or a path for a recording (``.rrd``).

    Keyword Args:
        application_id (str): the recording's application id in the viewer.
        hand_model: the hand's MJCF file drawn in 3D (the Allegro hand of the plant by default; its joints must
            be named as :data:`~torchrl_mpc.envs.scene.JOINT_NAMES`, in the measured state's order), or
            ``None`` for the plots alone.
        min_rows (int): a plant's steps are sent once this many are pending (a collected batch usually is
            that many; single steps, as from :class:`LiveViewTap`, wait for the rest): each send is one rerun
            chunk per entity, and chunks of one row each would make a recording many times larger.

    Call :meth:`log_batch` with each batch of one plant's steps (a ``plant_id`` from
    :class:`~torchrl_mpc.envs.PlantTag` names the plant, else plant 0), and :meth:`close` at the end (a
    recording file is complete once closed).
    """

    def __init__(self, target: str, *, application_id: str = "torchrl_mpc", hand_model=HAND_XML, min_rows: int = 10):
        try:
            import rerun as rr
        except ImportError as err:
            raise ImportError("the live view needs rerun: pip install -e '.[viewer]' (or pip install rerun-sdk)") from err
        self.rr, self.target = rr, str(target)
        self.rec = rr.RecordingStream(application_id)
        if self.target == "spawn":
            self.rec.spawn()
        elif self.target.startswith(("rerun+http://", "rerun+https://")):
            self.rec.connect_grpc(self.target)
        else:
            Path(self.target).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(self.target)
        self.steps: dict[str, int] = {}  # per plant (its subtree): steps logged so far
        self.last_controller: dict[str, str] = {}
        self.hand_model = None if hand_model is None else str(hand_model)
        self.hands: dict[str, dict] = {}  # per plant: its model's joints by name (logged once, on its first batch)
        if isinstance(min_rows, bool) or not isinstance(min_rows, int) or min_rows < 1:
            raise ValueError(f"min_rows={min_rows!r} is not allowed: it must be an integer >= 1")
        self.min_rows = min_rows
        self.pending: dict[str, tuple[np.ndarray, dict]] = {}  # per plant: steps and columns not sent yet

    def _hand(self, plant: str) -> dict:
        """The plant's hand model, logged on first use under ``<plant>/hand/model`` with frames ``<plant>/...``."""
        if plant not in self.hands:
            tree = self.rr.mjcf.MjcfTree.from_file_path(self.hand_model, f"{plant}/hand/model",
                                                         frame_prefix=f"{plant}/")
            tree.log_to_recording(self.rec)
            joints = {joint.name: joint for joint in tree.joints()}
            missing = [name for name in JOINT_NAMES if name not in joints]
            if missing:
                raise ValueError(f"{self.hand_model}: the hand model lacks the joints {missing} the measured state has")
            self.hands[plant] = joints
        return self.hands[plant]

    def log_batch(self, batch: TensorDictBase, name: str | None = None) -> None:
        """Log one plant's batch of steps (they follow that plant's earlier ones on the timeline); ``name``
        replaces ``plant<i>`` as the plant's subtree (e.g. an evaluation plant)."""
        plant_ids = batch.get(PLANT_ID_KEY, None)
        root = name if name is not None else f"plant{0 if plant_ids is None else int(plant_ids.reshape(-1)[0])}"
        columns = view_columns(batch)
        start = self.steps.get(root, 0)
        steps = np.arange(start, start + batch.numel())
        self.steps[root] = start + batch.numel()
        if root in self.pending:
            old_steps, old = self.pending.pop(root)
            if set(old) == set(columns):
                steps, columns = np.concatenate([old_steps, steps]), {k: np.concatenate([old[k], columns[k]]) for k in old}
            else:  # the plant's outputs changed (a shield added?): send what was pending first
                self._send(root, old_steps, old)
        if len(steps) < self.min_rows:
            self.pending[root] = (steps, columns)
        else:
            self._send(root, steps, columns)

    def flush(self) -> None:
        """Send every plant's pending steps."""
        for root in list(self.pending):
            self._send(root, *self.pending.pop(root))

    def _send(self, root: str, steps: np.ndarray, columns: dict) -> None:
        rr, rec = self.rr, self.rec
        plant, n = root, len(steps)
        index = [rr.TimeColumn(TIMELINE, sequence=steps)]
        for entity in ("hand/joint_pos", "hand/joint_target"):
            values = columns[entity]
            rec.send_columns(f"{root}/{entity}", indexes=index,
                             columns=rr.Scalars.columns(scalars=values.reshape(-1)).partition([values.shape[1]] * n))
        if self.hand_model is not None:  # pose the 3D hand: one transform per joint and step
            joints = self._hand(plant)
            for i, name in enumerate(JOINT_NAMES):
                rec.send_columns(f"{root}/hand/joints/{name}", indexes=index,
                                 columns=joints[name].compute_transform_columns(columns["hand/joint_pos"][:, i],
                                                                                clamp=False))
        rec.send_columns(f"{root}/object", indexes=index,
                         columns=rr.Transform3D.columns(translation=columns["object/translation"],
                                                        quaternion=columns["object/quaternion_xyzw"]))
        for entity in ("controller", "shield/intervened", "shield/hold", "reward", "rotation_rad", "dropped",
                       "weights_version"):
            if entity in columns:
                rec.send_columns(f"{root}/{entity}", indexes=index, columns=rr.Scalars.columns(scalars=columns[entity]))
        self._events(root, plant, steps, columns)

    def log_event(self, name: str, text: str, level: str = "INFO") -> None:
        """A text event in plant ``name``'s subtree, at its next step (e.g. an episode starts)."""
        self.rec.set_time(TIMELINE, sequence=self.steps.get(name, 0))
        self.rec.log(f"{name}/events", self.rr.TextLog(text, level=level))

    def _events(self, root: str, plant: str, steps: np.ndarray, columns: dict) -> None:
        """Text events: who takes over, when the shield intervenes (the moments a watcher looks for)."""
        rr, rec = self.rr, self.rec
        controller = columns.get("controller")
        intervened, hold = columns.get("shield/intervened"), columns.get("shield/hold")
        for i, step in enumerate(steps.tolist()):
            events = []
            if controller is not None:
                who = controller_label(int(controller[i]), held=hold is not None and bool(hold[i] > 0))
                if self.last_controller.get(plant) != who:
                    events.append((f"{who} in charge", "INFO"))
                    self.last_controller[plant] = who
            if intervened is not None and intervened[i] > 0:
                events.append(("shield intervened: a drop was predicted, the fallback takes over", "WARN"))
            for text, level in events:
                rec.set_time(TIMELINE, sequence=step)
                rec.log(f"{root}/events", rr.TextLog(text, level=level))

    def close(self) -> None:
        self.flush()
        self.rec.flush()
        self.rec.disconnect()


class LiveViewTap(Transform):
    """Appended to an env, sends every step to a :class:`LiveView` as it happens, under ``name``.

    For episodes that no collector yields in batches (the evaluation protocols' rollouts): the step's policy
    outputs (who acted, the shield's flags) with the state, reward and rotation after it; each reset logs an
    ``episode starts`` event.

    Examples:
        >>> class Recorder:  # any object with LiveView's log_batch / log_event (a LiveView needs rerun)
        ...     def __init__(self): self.rows = []
        ...     def log_batch(self, batch, name=None): self.rows.append((name, batch.numel()))
        ...     def log_event(self, name, text, level="INFO"): self.rows.append((name, text))
        >>> from torchrl_mpc.envs import make_env
        >>> recorder = Recorder()
        >>> env = make_env("rotation", gap="nominal", seed=0).append_transform(LiveViewTap(recorder, "eval"))
        >>> _ = env.rollout(3)
        >>> recorder.rows
        [('eval', 'episode starts'), ('eval', 1), ('eval', 1), ('eval', 1)]
    """

    _STEP_KEYS = (CONTROLLER_KEY, SHIELD_INTERVENED_KEY, SHIELD_HOLD_KEY, WEIGHTS_VERSION_KEY)
    _NEXT_KEYS = (MEASURED_STATE_KEY, "reward", "psi", "dropped")

    def __init__(self, view, name: str):
        super().__init__()
        self.view, self.name = view, name

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        step = TensorDict({key: tensordict.get(key) for key in self._STEP_KEYS if key in tensordict.keys()},
                          batch_size=tensordict.batch_size)
        step.set("next", next_tensordict.select(*self._NEXT_KEYS, strict=False))
        self.view.log_batch(step.reshape(-1), name=self.name)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.view.log_event(self.name, "episode starts")
        return tensordict_reset
