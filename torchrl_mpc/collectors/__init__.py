"""Collection with MPC guidance: the chunked MPC/policy schedule and the collector built on it.

The controller tags (``CONTROLLER_KEY``, ``POLICY``, ``MPC``, ``WEIGHTS_VERSION_KEY``) live in
:mod:`torchrl_mpc.keys` and are re-exported here for convenience.
"""
from torchrl_mpc.collectors.chunked_policy import ChunkedMixturePolicy
from torchrl_mpc.collectors.scaffolded import PlantCollector, ScaffoldedCollector, mixture_spec
from torchrl_mpc.collectors.schedule import ChunkSchedule, mpc_share
from torchrl_mpc.keys import CONTROLLER_KEY, MPC, POLICY, WEIGHTS_VERSION_KEY

__all__ = ["CONTROLLER_KEY", "ChunkSchedule", "ChunkedMixturePolicy", "MPC", "POLICY", "PlantCollector", "ScaffoldedCollector",
           "WEIGHTS_VERSION_KEY", "mixture_spec", "mpc_share"]
