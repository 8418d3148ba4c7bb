# Stage 4: evaluate the trained policy (and optionally the MPC) on fresh plant episodes; plot the curves.
defaults:
  - env: rotation             # config/env: the task and the plant
  - network: default          # config/network: the learner's networks
  - sac: default              # config/sac: SAC and the critic ensemble
  - mpc: cem_gait             # config/mpc: the MPC (hydra-instantiated)
  - shield: default           # config/shield: the MPC safety shield (off unless shield.enabled=true)
  - ablation: full            # which online run to evaluate: online/<ablation>_seed<seed>
  - override hydra/job_logging: stdout  # log to the terminal, not to files under run_dir
  - _self_

run_dir: runs/rotation        # reads online/<run_name>/checkpoint/, writes final.json there
seed: 0                       # the run's seed; evaluation plants are seeded apart (evaluate.seed_offset)
run_name: ${ablation.name}_seed${seed}  # which online run (folder under online/)
viewer: null                  # a live view of the evaluation episodes in rerun (pip install -e '.[viewer]'): null
                              # (none), spawn, rerun+http://HOST:PORT/proxy, or a recording file path (headless)

evaluate:
  episodes: 20                # rotation episodes for the learned policy (paper: 20 rotations)
  until_successes: null       # N: run episodes until N succeed (episodes caps the trials; paper: 20)
  mpc_episodes: 0             # the same for the MPC (0: skip; it is slow)
  consecutive_rotations: 0    # rotations in a row on one continuous episode, drops reset (paper: 1000)
  consecutive_max_steps: 200000  # cap on that test's env steps (5.6 simulated hours)
  consecutive_stall_steps: 600   # 60 s without a rotation: the run stops as a stall and is reset
  time_to_fall_episodes: 0    # fixed-length episodes on a continuous plant, timing the first drop (0: skip); with
                              # shield.enabled=true also behind the shield
  time_to_fall_s: 30.0        # each one's length (s; in-hand rotation papers report time-to-fall over 30 s)
  checkpoint: checkpoint      # in online/<ablation>_seed<seed>/: the last one (checkpoint/), snapshot_step12000.pt (20 min),
                              # or best.pt (the best periodic evaluation's learner: train's eval.keep_best=true)
  output: final.json          # written next to it
  seed_offset: 20000          # evaluation plants are seeded apart from training and periodic evals
  video: null                 # a path (relative to run_dir): an mp4 of the policy alone on a continuous plant, drops
                              # reset and counted; each frame shows time, rotations, speed, controller (MUJOCO_GL=egl)
  video_steps: 600            # the video's length in control steps (600: a minute of simulated time)
  video_size: [480, 640]      # [height, width] of its frames, at most [480, 640] (MuJoCo's offscreen buffer)
  video_strip_frames: 5       # evenly spaced frames in <video stem>_strip.png beside it, shown in report.md (0: none)

hydra:                        # hydra writes nothing: every output goes under run_dir, written by the script
  run:
    dir: .
  output_subdir: null
