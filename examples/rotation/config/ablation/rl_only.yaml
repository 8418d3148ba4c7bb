# RL Only: SAC from scratch, no MPC at all
name: rl_only
replay: false                 # R: 30 % of every minibatch from the fixed MPC buffer
pretrain: false               # P: start from the BC actor and Soft-SARSA critics
guidance: false               # G: the MPC runs chunks of online collection while its share decays
