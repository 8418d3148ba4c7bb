# Sim-to-real PPO baseline (paper: Stable-Baselines3 PPO, 192 envs, 15M steps; unlisted = SB3 defaults).
# Trained only in simulation: the twin's physics (5 ms) with the paper's domain randomisation
# (gap preset sim-dr) plus observation and action noise; then evaluated in that simulator and on the plant.
defaults:
  - override hydra/job_logging: stdout  # log to the terminal, not to files under run_dir
  - _self_

run_dir: runs/ppo
seed: 0
resume: true

env:
  task: rotation
  obj: hex45
  max_steps: 900              # 90 s episodes, as everywhere
  sim_gap: sim-dr             # the paper's DR ranges; nominal damping, no latency
  sim_physics_timestep: 0.005 # the twin's physics step (the plant runs 0.002)
  plant_gap: hardware-like    # the "real world" of every other experiment
  action_ema: 0.5             # part of the controller in sim and on the plant (paper)
  action_noise: 0.02          # sim only
  obs_noise:                  # sim only; per observation field (paper table; psi is its "yaw")
    joint_pos: 0.05
    object_pos_rel_palm: 0.01
    object_quat: 0.04
    psi: 0.05
    psi_prev: 0.05
    joint_vel: 0.2
    object_linvel: 0.04
    prev_action: 0.05

network:                      # SB3 MlpPolicy default: separate 64x64 tanh nets for policy and value
  num_cells: [64, 64]
  log_std_init: 0.0

ppo:
  num_envs: 16                # paper: 192 (subprocesses); here in one process (SerialEnv)
  rollout_steps: 128          # per env and update (paper: 128)
  total_frames: 1_000_000     # paper: 15M; the largest budget that fits this machine beside the other runs
  epochs: 10
  num_minibatches: 3          # per epoch (paper: 24,576 / 8,192 = 3)
  lr: 3.0e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_epsilon: 0.2
  entropy_coeff: 0.01
  critic_coeff: 0.5
  max_grad_norm: 0.5

evaluate:
  until_successes: 20         # the paper's protocol: trials until 20 rotations ("20/28")
  max_trials: 40
  seed_offset: 20000

checkpoint_every_updates: 20

hydra:                        # hydra writes nothing: every output goes under run_dir, written by the script
  run:
    dir: .
  output_subdir: null
