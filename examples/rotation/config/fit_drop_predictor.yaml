# Fit a drop predictor (torchrl_mpc.modules.DropPredictor) on the plant's rollouts of a trained policy, for the
# safety shield (shield.drop_predictor). The rollouts run on calibration plants, seeded apart from every evaluation.
defaults:
  - env: rotation             # config/env: the task and the plant
  - network: default          # config/network: the learner's networks
  - sac: default              # config/sac: SAC and the critic ensemble
  - ablation: full            # which online run: online/<ablation>_seed<seed>
  - override hydra/job_logging: stdout
  - _self_

run_dir: runs/rotation        # reads online/<run_name>/checkpoint/, writes the predictor and its report there
seed: 0
run_name: ${ablation.name}_seed${seed}

fit:
  checkpoint: checkpoint      # the policy whose rollouts are learned from (in online/<run_name>/)
  steps_per_mode: 60000       # plant steps with the deterministic actor, then as many with sampled actions
  episode_steps: 3000         # continuous episodes (a drop ends one early); each on a fresh plant draw
  seed_offset: 50000          # calibration plants: evaluation plants use 20000 (evaluate.seed_offset) and 777
  horizon: 10                 # a step is a drop-step when the plant drops within this many steps (1 s)
  false_alarm_rate: 0.005     # the warning threshold: this share of held-out steps far from a drop warn
  iterations: 4000            # Adam steps (batch 512)
  output: drop_predictor.pt   # in online/<run_name>/; the report goes beside it (<stem>.json)

hydra:
  run:
    dir: .
  output_subdir: null
