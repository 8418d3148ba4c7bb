# Stage 1: collect MPC demonstrations on the hardware-like plant (the fixed offline buffer).
defaults:
  - override hydra/job_logging: stdout  # log to the terminal, not to files under run_dir
  - _self_

run_dir: runs/rotation        # every stage reads and writes under this folder
seed: 0                       # seeds the plant's gap draws, sensor noise and the MPC's sampling

env:
  task: rotation              # rotation | reorientation
  obj: hex45                  # hex45 | hex35 | cylinder55
  gap: hardware-like          # reality-gap preset of the plant: hardware-like | nominal
  max_steps: 900              # episode horizon (90 s at 10 Hz)

collect:
  num_trajectories: 20        # successful full rotations to keep (paper: 20)
  max_attempts: 40            # give up after this many attempts (failures are counted, not kept)
  max_minutes: null           # or stop after this much simulated MPC interaction (reorientation: 7)
  capacity: 100000            # storage rows of the offline buffer

mpc:                          # CEM over gait primitives on the 5 ms nominal twin (torchrl_mpc.modules.MPCPolicy)
  horizon: 6                  # control steps planned (0.6 s)
  num_samples: 24             # candidates per CEM iteration
  num_elites: 4               # candidates kept per iteration
  iterations: 1               # CEM iterations per control step (warm-started across steps)
  target_speed_deg_s: 10.0    # predicted progress beyond this speed earns nothing (cautious demonstrator)
  twin_timestep: 0.005        # twin physics step (s)

hydra:                        # hydra writes nothing: every output goes under run_dir, written by the script
  run:
    dir: .
  output_subdir: null
