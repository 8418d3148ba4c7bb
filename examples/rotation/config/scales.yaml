# Hydra overrides per stage for run_all.py --scale NAME.
small:                        # the README's main job (its outcome on 6 seeds: experiments/demo_seeds/results.md)
  start_from: hex45_seed0     # pretrained/<name>.pt: the paper-scale BC + Soft-SARSA learner (--from-scratch: pretrain here)
  collect: [collect.num_trajectories=5]
  pretrain: [pretrain.bc_steps=2000, pretrain.sarsa_steps=3000, pretrain.log_every=250]  # with --from-scratch only
  # std 0.05: the plant drops the object far more often under the paper's exploration noise (std 0.3;
  # experiments/exploration_noise) and the policy's online data then teach the critic to stop rotating
  # (experiments/collapse)
  # 4 online minutes at UTD 2 with the critic lr x3 and a shorter actor warm-up: the former demo's summed step sizes
  # (6 minutes at UTD 4) in a third of its updates, chosen on calibration seed 70003 (experiments/demo_budget);
  # evaluated every online minute; the learner of the best evaluation is the one deployed (eval.keep_best: the
  # run can end inside the dip that experiments/collapse describes; experiments/demo_steady); the learner's threads
  # timed at every checkpoint (a newcomer's machine may be busy: benchmarks/threads.py)
  train: [online.total_steps=2400, online.utd=2, online.actor_every=2, online.start_std=0.05, optim.critic_lr=9e-5,
          optim.actor_warmup_updates=88900, eval.every_steps=600, eval.episodes=3, schedule.ramp_steps=800,
          checkpoint_every_steps=400, eval.keep_best=true, learner.threads=auto]
  # no MPC episodes here: the report sets the policy beside the MPC's own collection on the same plant (its 5
  # demonstrations above), which saves the main job a third of its evaluation
  evaluate: [evaluate.episodes=5, evaluate.mpc_episodes=0, evaluate.video=final_policy.mp4, evaluate.checkpoint=best.pt]
paper:                        # the paper's settings (long on a small CPU: the learner dominates)
  collect: []
  pretrain: []
  train: []
  evaluate: [evaluate.episodes=20, evaluate.mpc_episodes=20]
tiny:                         # smoke test of every stage (tests/test_examples.py)
  collect: [collect.num_trajectories=1, collect.max_attempts=3]
  pretrain: [pretrain.bc_steps=20, pretrain.sarsa_steps=20, pretrain.log_every=10, pretrain.batch_size=32,
             "network.num_cells=[32,32]"]
  train: [online.total_steps=40, online.frames_per_batch=20, online.utd=1, online.actor_every=1, online.batch_size=32,
          online.learning_starts=20, eval.every_steps=20, eval.episodes=1, eval.max_steps=10,
          schedule.ramp_steps=30, schedule.chunk_length=5, checkpoint_every_steps=20, "snapshot_steps=[20]",
          mpc.horizon=2, mpc.num_samples=4, mpc.num_elites=2, "network.num_cells=[32,32]"]
  evaluate: [evaluate.episodes=1, env.max_steps=10, "network.num_cells=[32,32]", evaluate.mpc_episodes=1,
             mpc.horizon=2, mpc.num_samples=4, mpc.num_elites=2, evaluate.video=final_policy.mp4, evaluate.video_steps=3]
