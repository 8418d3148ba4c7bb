# @package _global_
# Exploration the plant takes (not in the paper; experiments/exploration_noise, docs/results.md drop hypotheses):
# sampled at the paper's std 0.3 the pretrained policy drops the prism on the plant far more often than at 0.05
# (the drops per std: experiments/exploration_noise/pretrained_hex45_seed0.md). Online collection therefore starts at
# std 0.05, and SAC's entropy target is that policy's entropy on the MPC data's states (same file), so that the
# temperature does not raise the noise back to the paper's target's (-16; the std it corresponds to: same file). The
# temperature then falls, but the noise still widens over the first minutes: the entropy bonus's gradient on the std
# head has one sign at every state, so Adam moves it at the actor's learning rate whatever the temperature's size
# (experiments/critic_conservatism, second round).
online:
  start_std: 0.05
sac:
  target_entropy: -32
