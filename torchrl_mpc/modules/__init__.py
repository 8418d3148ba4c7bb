"""Policy-side modules: the MPC (CEM over gait primitives on the digital twin) and the learner's networks."""
from torchrl_mpc.modules.cem import CEM
from torchrl_mpc.modules.drop_predictor import DropPredictor
from torchrl_mpc.modules.costs import GraspCost, HeadingCost, Prediction, RotationCost, heading, predicted_drop, rotation_progress
from torchrl_mpc.modules.mpc import MPC_TASKS, MPCPolicy, make_allegro_mpc
from torchrl_mpc.modules.primitives import GAIT_NAMES, GaitPrimitives
from torchrl_mpc.modules.risk_quantile import RunningQuantile
from torchrl_mpc.modules.safety_shield import SafetyShield
from torchrl_mpc.modules.twin_rollout import StateLayout, TwinRollout

# --- learning: SAC actor and critic ensemble (actor.py, critic.py) ---
from torchrl_mpc.modules.activation import SigmoidTanh
from torchrl_mpc.modules.actor import GaussianActorNet, make_actor, set_constant_std
from torchrl_mpc.modules.critic import EnsembleMLP, make_critic

__all__ = [
    "CEM",
    "DropPredictor",
    "GAIT_NAMES",
    "GaitPrimitives",
    "GraspCost",
    "HeadingCost",
    "MPC_TASKS",
    "MPCPolicy",
    "Prediction",
    "RotationCost",
    "RunningQuantile",
    "SafetyShield",
    "StateLayout",
    "TwinRollout",
    "heading",
    "make_allegro_mpc",
    "predicted_drop",
    "rotation_progress",
    # learning
    "EnsembleMLP",
    "GaussianActorNet",
    "SigmoidTanh",
    "make_actor",
    "make_critic",
    "set_constant_std",
]
