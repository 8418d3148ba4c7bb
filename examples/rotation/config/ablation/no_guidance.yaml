# No Guidance: R + P
name: no_guidance
replay: true                 # R: 30 % of every minibatch from the fixed MPC buffer
pretrain: true               # P: start from the BC actor and Soft-SARSA critics
guidance: false               # G: the MPC runs chunks of online collection while its share decays
