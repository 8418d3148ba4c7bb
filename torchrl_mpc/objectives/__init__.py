"""Losses of the learning pipeline, in pipeline order.

- :class:`BCPretrainLoss`: behaviour cloning of the actor's pre-tanh mean on the MPC demonstrations.
- :class:`SoftSARSALoss`: critic-ensemble pretraining with the recorded next action and the frozen BC actor.
- :class:`EnsembleSACLoss`: online SAC with the 10-critic ensemble (REDQ-style targets), batched.
- :class:`RiskCriticLoss`: beside it, the discounted probability of a drop (a safety critic), from the replay's drops.
"""
from torchrl_mpc.objectives.bc import BCPretrainLoss
from torchrl_mpc.objectives.risk_critic import RiskCriticLoss
from torchrl_mpc.objectives.sac_ensemble import EnsembleSACLoss
from torchrl_mpc.objectives.soft_sarsa import SoftSARSALoss

__all__ = ["BCPretrainLoss", "EnsembleSACLoss", "RiskCriticLoss", "SoftSARSALoss"]
