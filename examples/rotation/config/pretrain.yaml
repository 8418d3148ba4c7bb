# Stage 2: pretrain the actor by behaviour cloning and the critics by Soft-SARSA on the MPC data.
defaults:
  - env: rotation             # config/env: the task and the plant
  - network: default          # config/network: the learner's networks
  - sac: default              # config/sac: SAC and the critic ensemble
  - mpc: cem_gait             # config/mpc: the MPC (hydra-instantiated)
  - override hydra/job_logging: stdout  # log to the terminal, not to files under run_dir
  - _self_

run_dir: runs/rotation        # reads <run_dir>/mpc_data, writes <run_dir>/<pretrain_dir>
seed: 0                       # seeds the networks' init and the minibatch draws
pretrain_dir: pretrain        # e.g. pretrain_seed1: another seed's pretraining on the same MPC data
resume: true                  # skip when <pretrain_dir>/learner.pt exists (false: pretrain again)

pretrain:
  batch_size: 256             # transitions per BC and Soft-SARSA minibatch
  bc_steps: 12000             # behaviour-cloning gradient steps (paper: 12,000)
  bc_lr: 3.0e-3               # Adam learning rate of BC
  bc_std: 0.3                 # constant std of the actor after BC (mean-only BC)
  action_eps: 0.02            # demo actions clipped to [-1+eps, 1-eps] before arctanh
  return_temperature: 20.0    # episode sampling: softmax(return / temperature); returns span tens
  top_k: null                 # only the top-K episodes by return (null: all)
  sarsa_steps: 50000          # Soft-SARSA gradient steps (paper: 50,000)
  sarsa_lr: 3.0e-5            # Adam learning rate of the critics (no warm-up)
  alpha_eff: 0.02             # fixed entropy temperature of the Soft-SARSA backup
  init_from: null             # a learner file to start from (null: fresh networks), e.g. a shipped pretrained/<name>.pt,
                              # refined on this run's MPC data with bc_steps=0
  log_every: 500              # steps between metric rows
  checkpoint_every: 2000      # steps between crash-safe checkpoints (<pretrain_dir>/checkpoint): a rerun resumes

logger:
  backend: csv                # csv | wandb (offline mode, no account needed)

hydra:                        # hydra writes nothing: every output goes under run_dir, written by the script
  run:
    dir: .
  output_subdir: null
