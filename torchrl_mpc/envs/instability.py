"""Whether a MuJoCo simulation diverged: MuJoCo resets a diverged ``MjData`` to the model's defaults by itself.

On a bad position, velocity or acceleration (NaN, inf or huge) ``mj_step`` warns, resets the data to ``qpos0`` and goes
on, so the state afterwards is finite and plausible: the object back at its default pose, the hand at zero. A plant
that ran on would hand a lost object back to the controller, and a look-ahead would judge a blow-up safe. The only
trace is the warning counter, which this reads.
"""
from __future__ import annotations

import mujoco

__all__ = ["DIVERGENCE_WARNINGS", "divergences"]

#: The warnings MuJoCo raises (and resets the data on) when the simulation blows up.
DIVERGENCE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                       mujoco.mjtWarning.mjWARN_BADQACC)


def divergences(data: mujoco.MjData) -> int:
    """How many times ``data`` diverged (and was reset by MuJoCo) since it was made or last reset by ``mj_resetData``.

    Examples:
        >>> import mujoco, numpy as np
        >>> model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body>"
        ...                                        "</worldbody></mujoco>")
        >>> data = mujoco.MjData(model)
        >>> mujoco.mj_step(model, data); divergences(data)
        0
        >>> data.qvel[0] = np.inf  # a blow-up: MuJoCo warns and resets the data
        >>> mujoco.mj_step(model, data); divergences(data), bool(np.isfinite(data.qpos).all())
        (1, True)
    """
    return sum(int(data.warning[w].number) for w in DIVERGENCE_WARNINGS)
