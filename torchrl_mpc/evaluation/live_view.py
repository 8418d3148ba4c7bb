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

The asynchronous runner feeds it every batch it receives (``AsyncRunner(viewer=LiveView(...))``, or
``viewer=...`` on ``examples/rotation/train_async.py``): the view follows the plants with the delay of one
batch, from the learner's process, whichever backend runs the plants.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tensordict import TensorDictBase

from torchrl_mpc.envs import MEASURED_STATE_KEY, PLANT_ID_KEY, unpack_measured_state
from torchrl_mpc.envs.scene import HAND_XML, JOINT_NAMES
from torchrl_mpc.keys import CONTROLLER_KEY, SHIELD_INTERVENED_KEY, WEIGHTS_VERSION_KEY, controller_label

__all__ = ["LiveView", "view_columns"]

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

    Call :meth:`log_batch` with each batch of one plant's steps (a ``plant_id`` from
    :class:`~torchrl_mpc.envs.PlantTag` names the plant, else plant 0), and :meth:`close` at the end (a
    recording file is complete once closed).
    """

    def __init__(self, target: str, *, application_id: str = "torchrl_mpc", hand_model=HAND_XML):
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
        self.steps: dict[int, int] = {}  # per plant: steps logged so far
        self.last_controller: dict[int, str] = {}
        self.hand_model = None if hand_model is None else str(hand_model)
        self.hands: dict[int, dict] = {}  # per plant: its model's joints by name (logged once, on its first batch)

    def _hand(self, plant: int) -> dict:
        """The plant's hand model, logged on first use under ``plant<i>/hand/model`` with frames ``plant<i>/...``."""
        if plant not in self.hands:
            tree = self.rr.mjcf.MjcfTree.from_file_path(self.hand_model, f"plant{plant}/hand/model",
                                                         frame_prefix=f"plant{plant}/")
            tree.log_to_recording(self.rec)
            joints = {joint.name: joint for joint in tree.joints()}
            missing = [name for name in JOINT_NAMES if name not in joints]
            if missing:
                raise ValueError(f"{self.hand_model}: the hand model lacks the joints {missing} the measured state has")
            self.hands[plant] = joints
        return self.hands[plant]

    def log_batch(self, batch: TensorDictBase) -> None:
        """Send one plant's batch of steps (they follow that plant's earlier ones on the timeline)."""
        rr, rec = self.rr, self.rec
        plant_ids = batch.get(PLANT_ID_KEY, None)
        plant = 0 if plant_ids is None else int(plant_ids.reshape(-1)[0])
        columns = view_columns(batch)
        n = batch.numel()
        start = self.steps.get(plant, 0)
        steps = np.arange(start, start + n)
        self.steps[plant] = start + n
        index = [rr.TimeColumn(TIMELINE, sequence=steps)]
        root = f"plant{plant}"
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

    def _events(self, root: str, plant: int, steps: np.ndarray, columns: dict) -> None:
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
        self.rec.flush()
        self.rec.disconnect()
