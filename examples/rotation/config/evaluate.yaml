# Stage 4: evaluate the trained policy (and optionally the MPC) on fresh plant episodes; plot the curves.
defaults:
  - ablation: full            # which online run to evaluate: online/<ablation>_seed<seed>
  - override hydra/job_logging: stdout  # log to the terminal, not to files under run_dir
  - _self_

run_dir: runs/rotation
seed: 0
run_name: ${ablation.name}_seed${seed}  # which online run (folder under online/)

env:
  task: rotation
  obj: hex45
  gap: hardware-like
  max_steps: 900

network:
  num_cells: [256, 256]
  ensemble_size: 10

sac:                          # only to rebuild the learner from its checkpoint
  gamma: 0.995
  tau: 0.01
  alpha_init: 0.05
  target_entropy: -16
  sub_sample_len: 2

evaluate:
  episodes: 20                # rotation episodes for the learned policy (paper: 20 rotations)
  until_successes: null       # N: run episodes until N succeed (episodes caps the trials; paper: 20)
  mpc_episodes: 0             # the same for the MPC (0: skip; it is slow)
  consecutive_rotations: 0    # rotations in a row on one continuous episode, drops reset (paper: 1000)
  consecutive_max_steps: 200000  # cap on that test's env steps (5.6 simulated hours)
  consecutive_stall_steps: 600   # 60 s without a rotation: the run stops as a stall and is reset
  checkpoint: checkpoint      # in online/<ablation>_seed<seed>/: the last one (checkpoint/), or snapshot_step12000.pt (20 min)
  output: final.json          # written next to it
  seed_offset: 20000          # evaluation plants are seeded apart from training and periodic evals
  video: null                 # a path (relative to run_dir): an mp4 of one policy-only episode (MUJOCO_GL=egl)
  video_steps: 300            # at most this many control steps in the video (30 s)

mpc:
  horizon: 6
  num_samples: 24
  num_elites: 4
  iterations: 1
  target_speed_deg_s: 10.0
  twin_timestep: 0.005

hydra:                        # hydra writes nothing: every output goes under run_dir, written by the script
  run:
    dir: .
  output_subdir: null
