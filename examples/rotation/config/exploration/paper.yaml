# @package _global_
# The paper's exploration: online collection samples the pretrained actor at its BC std (pretrain.bc_std, 0.3),
# and SAC's temperature is tuned toward the entropy target -action_dim.
online:
  start_std: null             # keep the pretrained std
sac:
  target_entropy: -16         # -action_dim
