# @package _global_
# The paper's exploration: online collection samples the pretrained actor at its BC std (pretrain.bc_std, 0.3),
# and SAC's temperature is tuned toward config/sac's entropy target (-action_dim, -16), which this leaves as it is.
online:
  start_std: null             # keep the pretrained std
