# @package _global_
# Exploration the plant takes (not in the paper; experiments/exploration_noise, docs/results.md drop hypotheses):
# sampled at the paper's std 0.3 the pretrained policy drops the prism in 10 of 10 plant episodes, at 0.05 in 4 of 10.
# Online collection therefore starts at std 0.05, and SAC's entropy target is that policy's entropy (-31.96 on the
# MPC data's states, same file), so that the temperature does not raise the noise back to the paper's target's
# (-16: std 0.135, where the sampled pretrained policy dropped in 6 of 10 episodes).
online:
  start_std: 0.05
sac:
  target_entropy: -32
