# SAC with the critic ensemble (shared by Soft-SARSA pretraining: its critics become SAC's).
gamma: 0.995                  # discount
tau: 0.01                     # Polyak factor of the target critics
alpha_init: 0.05              # initial SAC temperature (auto-tuned online)
target_entropy: -16           # -action_dim
sub_sample_len: 2             # target critics drawn per backup: min over 2 random ones (REDQ-style)
