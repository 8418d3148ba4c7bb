# Full method: offline replay R, pretraining P and online guidance G
name: full
replay: true                 # R: 30 % of every minibatch from the fixed MPC buffer
pretrain: true               # P: start from the BC actor and Soft-SARSA critics
guidance: true               # G: the MPC runs chunks of online collection while its share decays
