"""The process's random states (torch, numpy, Python) as tensors and JSON, so a checkpoint never pickles them."""
from __future__ import annotations

import json
import random

import numpy as np
import torch

__all__ = ["rng_state", "set_rng_state"]


def rng_state() -> dict:
    """torch's, numpy's and Python's global random states in a ``weights_only``-loadable form.

    Examples:
        >>> state = rng_state(); a = torch.rand(1).item()
        >>> set_rng_state(state); a == torch.rand(1).item()
        True
    """
    np_state = np.random.get_state()
    return dict(torch=torch.get_rng_state(), numpy=json.dumps(np_state[1].tolist()), numpy_pos=int(np_state[2]),
                python=json.dumps(random.getstate()[1]))


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", np.array(json.loads(state["numpy"]), dtype=np.uint32), state["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(json.loads(state["python"])), None))
