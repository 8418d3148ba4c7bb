# What docs/results.md reports (read by examples/results/make_results.py, which copies each run's small result
# files beside this file: runs/, adaptation/, reorientation/, drop_hypotheses/, ppo/). Each experiment is a run_dir
# whose online runs are tabulated and plotted together (runs: only the runs named, where experiments share a run_dir);
# the commands are printed in the doc as the way to regenerate it.
machine: x86_64, 2 CPU cores, no GPU   # where the committed runs ran (the doc names it, wherever it is rebuilt)
experiments:
  paper_utd8:
    run_dir: runs/rotation
    title: Full method at the paper's settings (UTD 8)
    note: The paper's update-to-data ratio of 8 runs at about 0.6x real time on this machine, so this run covers 15 online minutes.
    commands:
      - python examples/rotation/run_all.py --scale paper --ablation full --seed 0 --run-dir runs/rotation train:online.total_steps=9000
  grid_utd2:
    run_dir: runs/grid_utd2
    title: Ablations over a 45-minute online window at UTD 2
    note: >-
      Deviation forced by the machine: 2 critic updates (and 1 actor update) per env step instead of 8, with two to four
      runs side by side on the 2 cores, one torch thread each (the wall column shows what each window cost).
      Same MPC dataset as the UTD-8 run; seed 0 starts from its pretrained learner, seeds 1 and 2 pretrain their own on
      that dataset (pretrain_seed<k>); everything else is the paper's setting.
    commands:
      - mkdir -p runs/grid_utd2 && cp -r runs/rotation/mpc_data runs/rotation/pretrain runs/grid_utd2/
      - bash experiments/grid_utd2/grid_utd2.sh full:0 no_pretrain:0        # then, when they finish:
      - bash experiments/grid_utd2/grid_utd2.sh guidance_only:0 no_guidance:0
      - bash experiments/grid_utd2/grid_utd2.sh replay_only:0 rl_only:0
      - bash experiments/grid_utd2/grid_utd2.sh full:1 full:2                # seeds 1 and 2 pretrain their own learner first
      - bash experiments/grid_utd2/grid_utd2.sh no_guidance:1 no_pretrain:1
  continuous:
    run_dir: runs/continuous
    title: Full method with continuous training episodes (UTD 2)
    note: >-
      As full_seed0 of the grid (same MPC data and pretrained learner, UTD 2), but training episodes go on after each full
      rotation (env.continuous=true) until a drop or the 90 s cap, so the learner also sees the states after a rotation
      that the 1000-rotation test meets. Periodic evaluations still end at one rotation.
    commands:
      - mkdir -p runs/continuous && cp -r runs/rotation/mpc_data runs/rotation/pretrain runs/continuous/
      - >-
        OMP_NUM_THREADS=1 python examples/rotation/train_online.py run_dir=runs/continuous ablation=full seed=0
        online.utd=2 online.actor_every=2 env.continuous=true
  low_noise_utd2:
    run_dir: runs/safety
    runs: [full_seed0, full_seed1, full_seed2]
    title: Full method with low-noise exploration over the 45-minute window (UTD 2)
    note: >-
      As the grid's full runs (UTD 2, one torch thread each, three runs side by side), with exploration=low_noise:
      online collection starts at std 0.05 instead of the pretrained 0.3 and SAC's entropy target is -32 instead of
      -16 (config/exploration/low_noise.yaml says why). Not the paper's setting. All three seeds start from the same
      pretrained learner (runs/paper/pretrain, the demo's shipped learner's) on the same MPC dataset (runs/paper/mpc_data);
      the seeds differ in the online stage only (plant draws, schedule, sampling), unlike the grid's seeds 1 and 2.
      The evaluation at minute 0 is that pretrained learner's, before any online step.
    commands:
      - mkdir -p runs/safety && cp -r runs/paper/mpc_data runs/paper/pretrain runs/safety/
      - SHARED_PRETRAIN=1 RUN_DIR=runs/safety OVERRIDES=exploration=low_noise bash experiments/grid_utd2/grid_utd2.sh full:0 full:1 full:2
  low_noise_variants:
    run_dir: runs/safety
    runs: [continuous_low_noise_seed0, shield_low_noise_seed0, shield_low_noise_seed1, shield_low_noise_seed2,
           shield_safer_low_noise_seed0, speedcap_low_noise_seed0]
    title: "Low-noise exploration, one change each: continuous episodes, collection behind the shield, the speed cap (45 minutes, UTD 2)"
    note: >-
      As the low-noise full runs above (the same MPC data and pretrained learner, exploration=low_noise, UTD 2, one
      torch thread; seed k as their full_seed<k>), with one change each. continuous_low_noise: training episodes go on
      after each full rotation (env.continuous=true) until a drop or the 90 s cap, so the episode's end and its bonus no
      longer sit at the end of the rotation. shield_low_noise: the policy collects behind the MPC safety shield
      (shield.enabled=true); the shield's MPC chunks are stored and counted as the MPC's. shield_safer_low_noise: the
      same with the shield's safer fallback (shield.fallback=safer: per step, the MPC's action or the last command held,
      whichever the twin predicts keeps the prism), run beside the fallback tests of the shield section (three to four
      processes on the 2 cores). speedcap_low_noise: rotation
      beyond 60 deg/s earns no reward (env.reward_speed_cap_deg_s=60; the paper's policy turns at 55). All start from
      the pretrained learner that the evaluation at minute 0 finds at 5/5 on seed 0. Three runs side by side on the 2
      cores each time (seed 0's two with the low-noise reorientation run, the shielded one at the lowest CPU priority
      for its first 45 minutes of wall time; then shield seeds 1 and 2 with the speed cap): the wall column is not a
      speed figure.
    commands:
      - >-
        OMP_NUM_THREADS=1 python examples/rotation/train_online.py run_dir=runs/safety ablation=full seed=0
        run_name=continuous_low_noise_seed0 online.utd=2 online.actor_every=2 exploration=low_noise env.continuous=true
      - >-
        for s in 0 1 2; do OMP_NUM_THREADS=1 python examples/rotation/train_online.py run_dir=runs/safety ablation=full
        seed=$s run_name=shield_low_noise_seed$s online.utd=2 online.actor_every=2 exploration=low_noise
        shield.enabled=true; done
      - >-
        OMP_NUM_THREADS=1 python examples/rotation/train_online.py run_dir=runs/safety ablation=full seed=0
        run_name=shield_safer_low_noise_seed0 online.utd=2 online.actor_every=2 exploration=low_noise
        shield.enabled=true shield.fallback=safer
      - >-
        OMP_NUM_THREADS=1 python examples/rotation/train_online.py run_dir=runs/safety ablation=full seed=0
        run_name=speedcap_low_noise_seed0 online.utd=2 online.actor_every=2 exploration=low_noise
        env.reward_speed_cap_deg_s=60
  async_wall:
    run_dir: runs/paper
    title: Full method on the clock (asynchronous actor and learner, real time)
    note: >-
      train_async.py: the plant runs in its own process on the wall clock at time_scale 1 (real time), the learner
      beside it learns as fast as it can, capped at the paper's UTD 8, and publishes the actor's weights every 40
      critic updates; the MPC plans inside the plant's 100 ms ticks while the learner runs. Same MPC dataset and
      pretrained learner as the demo's shipped learner (runs/paper). The lockstep rows above freeze the plant while
      they learn; this one does not, so its UTD is what 2 cores achieve in real time. Most of its MPC misses fell in
      its first online minutes, while lint and compile commands ran beside it on the same 2 cores (realtime.json
      lists the first misses with their online step); benchmarks/realtime.py, run on an idle machine, is the clean figure.
    commands:
      - python examples/rotation/collect_mpc_data.py run_dir=runs/paper    # the shipped learner's inputs
      - python examples/rotation/pretrain.py run_dir=runs/paper
      - >-
        python examples/rotation/train_async.py run_dir=runs/paper run_name=async_full_seed0 env.clock=wall
        env.time_scale=1 online.total_steps=27000 seed=0
window_targets:               # experiments whose full-method runs the window targets are checked on (label: their setting;
                              # <experiment>/<ablation>: its <ablation>_seed<k> runs instead)
  grid_utd2: the paper's exploration
  low_noise_utd2: exploration=low_noise
  low_noise_variants/shield_low_noise: exploration=low_noise, trained behind the MPC safety shield
extended:                     # the extended evaluation after 20 online minutes and the 1000-rotation test
  experiment: grid_utd2
  run: full_seed0
  file: extended.json
  command: >-
    python examples/rotation/evaluate.py run_dir=runs/grid_utd2 evaluate.checkpoint=snapshot_step12000.pt
    evaluate.output=extended.json evaluate.episodes=40 evaluate.until_successes=20 evaluate.mpc_episodes=40
  other_seeds:                # the same protocol, policy only, on the other seeds' 20-minute snapshots
    runs: [full_seed1, full_seed2, low_noise_utd2/full_seed0, low_noise_utd2/full_seed1, low_noise_utd2/full_seed2]
    command: >-
      for s in 1 2; do python examples/rotation/evaluate.py run_dir=runs/grid_utd2 seed=$s
      evaluate.checkpoint=snapshot_step12000.pt evaluate.output=extended.json evaluate.episodes=40
      evaluate.until_successes=20; done;
      for s in 0 1 2; do python examples/rotation/evaluate.py run_dir=runs/safety seed=$s
      evaluate.checkpoint=snapshot_step12000.pt evaluate.output=extended.json evaluate.episodes=40
      evaluate.until_successes=20; done
  consecutive:                # the 1000-rotation test, one per learner (experiment, run: another run than the above)
    - label: full_seed0 at 20 online minutes
      file: consecutive.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/grid_utd2 evaluate.checkpoint=snapshot_step12000.pt
        evaluate.output=consecutive.json evaluate.episodes=1 evaluate.consecutive_rotations=1000
    - label: full_seed0 at 45 online minutes
      file: consecutive_45min.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/grid_utd2 evaluate.checkpoint=checkpoint
        evaluate.output=consecutive_45min.json evaluate.episodes=1 evaluate.consecutive_rotations=1000
    - label: full_seed1 at 45 online minutes
      run: full_seed1
      file: consecutive_45min.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/grid_utd2 seed=1 evaluate.checkpoint=checkpoint
        evaluate.output=consecutive_45min.json evaluate.episodes=1 evaluate.consecutive_rotations=1000
    - label: full_seed2 at 45 online minutes
      run: full_seed2
      file: consecutive_45min.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/grid_utd2 seed=2 evaluate.checkpoint=checkpoint
        evaluate.output=consecutive_45min.json evaluate.episodes=1 evaluate.consecutive_rotations=1000
    - label: continuous training, 45 online minutes
      experiment: continuous
      run: full_seed0
      file: consecutive_45min.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/continuous evaluate.checkpoint=checkpoint
        evaluate.output=consecutive_45min.json evaluate.episodes=1 evaluate.consecutive_rotations=1000
    - label: exploration=low_noise full_seed0 at 45 online minutes
      experiment: low_noise_utd2
      run: full_seed0
      file: consecutive_shield.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true evaluate.output=consecutive_shield.json
    - label: exploration=low_noise full_seed0 at 45 online minutes, behind the MPC safety shield
      experiment: low_noise_utd2
      run: full_seed0
      file: consecutive_shield.json
      key: consecutive_shield
    - label: exploration=low_noise full_seed1 at 45 online minutes
      experiment: low_noise_utd2
      run: full_seed1
      file: consecutive_45min.json
      command: >-
        for s in 1 2; do python examples/rotation/evaluate.py run_dir=runs/safety seed=$s evaluate.checkpoint=checkpoint
        evaluate.output=consecutive_45min.json evaluate.episodes=1 evaluate.consecutive_rotations=1000; done
    - label: exploration=low_noise full_seed2 at 45 online minutes
      experiment: low_noise_utd2
      run: full_seed2
      file: consecutive_45min.json
      command: >-
        for s in 1 2; do python examples/rotation/evaluate.py run_dir=runs/safety seed=$s evaluate.checkpoint=checkpoint
        evaluate.output=consecutive_45min.json evaluate.episodes=1 evaluate.consecutive_rotations=1000; done
    - label: exploration=low_noise, continuous training episodes, 45 online minutes
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=continuous_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true evaluate.output=consecutive_shield.json
    - label: exploration=low_noise, continuous training episodes, 45 online minutes, behind the MPC safety shield
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield_mpc.json   # the rerun with drop logging: the same test, figure for figure
      key: consecutive_shield
      command: >-
        for f in mpc hold safer; do python examples/rotation/evaluate.py run_dir=runs/safety
        run_name=continuous_low_noise_seed0 evaluate.episodes=5 evaluate.consecutive_rotations=1000 shield.enabled=true
        shield.fallback=$f evaluate.output=consecutive_shield_$f.json; done
    - label: exploration=low_noise, continuous training episodes, 45 online minutes, behind the shield, fallback hold
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield_hold.json
      key: consecutive_shield
    - label: exploration=low_noise, continuous training episodes, 45 online minutes, behind the shield, fallback safer
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield_safer.json
      key: consecutive_shield
    - label: >-
        exploration=low_noise, continuous training episodes, 45 online minutes, behind the shield, fallback safer,
        look-ahead drop radius 0.08 m
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield_safer_r08.json
      key: consecutive_shield
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=continuous_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true shield.fallback=safer shield.drop_radius=0.08
        evaluate.output=consecutive_shield_safer_r08.json
    - label: >-
        exploration=low_noise, continuous training episodes, 45 online minutes, behind the shield, fallback safer,
        warned also by the drop predictor fitted on the plant
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield_safer_predictor.json
      key: consecutive_shield
      command: >-
        python examples/rotation/fit_drop_predictor.py run_dir=runs/safety run_name=continuous_low_noise_seed0;
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=continuous_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true shield.fallback=safer shield.drop_predictor=drop_predictor.pt
        evaluate.output=consecutive_shield_safer_predictor.json
    - label: >-
        exploration=low_noise, continuous training episodes, 45 online minutes, behind the shield, the MPC's chunk of
        30 steps, warned also by the drop predictor fitted on the plant
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield_mpc_chunk30_predictor.json
      key: consecutive_shield
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=continuous_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true shield.chunk_length=30
        shield.drop_predictor=drop_predictor.pt evaluate.output=consecutive_shield_mpc_chunk30_predictor.json
    - label: >-
        exploration=low_noise, continuous training episodes, 45 online minutes, behind the shield, the MPC's chunk of
        60 steps, warned also by the drop predictor fitted on the plant
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield_mpc_chunk60_predictor.json
      key: consecutive_shield
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=continuous_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true shield.chunk_length=60
        shield.drop_predictor=drop_predictor.pt evaluate.output=consecutive_shield_mpc_chunk60_predictor.json
    - label: >-
        exploration=low_noise, continuous training episodes, 45 online minutes, behind the shield, fallback safer,
        chunk of 30 steps, warned also by the drop predictor fitted on the plant
      experiment: low_noise_variants
      run: continuous_low_noise_seed0
      file: consecutive_shield_safer_chunk30_predictor.json
      key: consecutive_shield
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=continuous_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true shield.fallback=safer shield.chunk_length=30
        shield.drop_predictor=drop_predictor.pt evaluate.output=consecutive_shield_safer_chunk30_predictor.json
    - label: exploration=low_noise, trained behind the MPC safety shield, seed 0, 45 online minutes
      experiment: low_noise_variants
      run: shield_low_noise_seed0
      file: consecutive_shield.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=shield_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true evaluate.output=consecutive_shield.json
    - label: exploration=low_noise, trained behind the MPC safety shield, seed 0, 45 online minutes, behind the shield
      experiment: low_noise_variants
      run: shield_low_noise_seed0
      file: consecutive_shield.json
      key: consecutive_shield
    - label: >-
        exploration=low_noise, trained behind the MPC safety shield, seed 0, 45 online minutes, behind the shield,
        fallback safer
      experiment: low_noise_variants
      run: shield_low_noise_seed0
      file: consecutive_shield_safer.json
      key: consecutive_shield
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=shield_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true shield.fallback=safer
        evaluate.output=consecutive_shield_safer.json
    - label: exploration=low_noise, trained behind the MPC safety shield, seed 1, 45 online minutes
      experiment: low_noise_variants
      run: shield_low_noise_seed1
      file: consecutive_45min.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=shield_low_noise_seed1 seed=1
        evaluate.episodes=5 evaluate.consecutive_rotations=1000 evaluate.output=consecutive_45min.json
    - label: exploration=low_noise, trained behind the MPC safety shield, seed 2, 45 online minutes
      experiment: low_noise_variants
      run: shield_low_noise_seed2
      file: consecutive_45min.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=shield_low_noise_seed2 seed=2
        evaluate.episodes=5 evaluate.consecutive_rotations=1000 evaluate.output=consecutive_45min.json
    - label: exploration=low_noise, speed reward capped at 60 deg/s, 45 online minutes
      experiment: low_noise_variants
      run: speedcap_low_noise_seed0
      file: consecutive_45min.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/safety run_name=speedcap_low_noise_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 evaluate.output=consecutive_45min.json
    - label: async full_seed0 at 45 online minutes (real time)
      experiment: async_wall
      run: async_full_seed0
      file: consecutive_shield.json
      command: >-
        python examples/rotation/evaluate.py run_dir=runs/paper run_name=async_full_seed0 evaluate.episodes=5
        evaluate.consecutive_rotations=1000 shield.enabled=true evaluate.output=consecutive_shield.json
    - label: async full_seed0 at 45 online minutes, behind the MPC safety shield
      experiment: async_wall
      run: async_full_seed0
      file: consecutive_shield.json
      key: consecutive_shield     # the same command's second test: the same plant seed, the policy behind the shield
ppo:
  run_dir: runs/ppo
  command: python examples/ppo_baseline/train_ppo.py run_dir=runs/ppo
adaptation:                   # hex35 and cylinder55 from the full-method policy, guidance only
  run_dir: runs/adaptation
  command: python examples/adaptation/run_adaptation.py
  also:                       # the same from the low-noise full method's learner, adapting with low-noise exploration
    - run_dir: runs/adaptation_low_noise
      command: >-
        python examples/adaptation/run_adaptation.py --run-dir runs/adaptation_low_noise --tag low_noise
        --source runs/safety/online/full_seed0/checkpoint --objects cylinder55 train:exploration=low_noise
reorientation:                # goal-conditioned reorientation, full method
  run_dir: runs/reorientation
  command: python examples/reorientation/run_reorientation.py
  also:                       # the same with low-noise exploration in the online stage (its own MPC data and pretraining)
    - run_dir: runs/reorientation_low_noise
      command: >-
        python examples/reorientation/run_reorientation.py --run-dir runs/reorientation_low_noise --tag low_noise
        train:exploration=low_noise
target_notes:                 # what we think limits a missed target, shown only while it is missed (no figures
                              # here: every number in the doc comes from the result files). limit: one line, for
                              # the targets table; why: the reasoning, in the section below it
  drops:
    limit: "the paper's exploration noise is more than the plant takes (the next rows: less noise)"
    why: >-
      Not the speed reward: capping it at 60 deg/s left the drops about where they were in 15 minutes (drop hypotheses
      section), and most drops come while the object turns slowly or backwards over the second before them, not while it
      spins fast. Not the plant's finger speed either (experiments/plant_fidelity). Every run goes through a phase a
      few minutes into the online stage where the policy stops rotating and re-learns (the curves); the drops climb once
      it rotates fast again. A higher update budget helped once: the real-time run, whose learner reached a higher UTD on
      the clock than these runs' 2, dropped less than any of them (the on-the-clock section; one seed). Training behind
      the MPC safety shield dropped less than the baseline in 15 minutes, only in MPC chunks, but learned more slowly
      (drop hypotheses section). The paper's exploration noise (std 0.3) is more than our plant takes: sampled at it, the
      pretrained policy drops the prism in every episode (experiments/exploration_noise). Collecting at std 0.05
      instead shortened the early collapse and delayed the first drops, but they climbed once the temperature had raised
      the noise back to SAC's target entropy; with the target lowered to that std's entropy as well
      (exploration=low_noise), the drops fell most: the next row, three seeds over the window, and experiments/collapse.
  drops:low_noise_utd2:
    limit: "fast rotations dropped early in the episode, near the rotation's end; UTD 8 not yet run"
    why: >-
      The drops still climb through the window once the policy is fast, at about the same pace on every seed (the
      low-noise section's curves). Almost all of them come from the policy in the first 50 steps of an episode and in
      the last third of the rotation (each run's drops.md), while it turns faster than the paper's policy does. Not the
      episode's end at the full rotation and its bonus: the same run with continuous episodes dropped more, not less
      (continuous_low_noise, the low-noise variants section), as continuous episodes did with the paper's exploration
      (the continuous section against the grid's full_seed0). Behind the MPC safety shield the same run dropped less
      (shield_low_noise, the same section). Nor is it the speed reward: with rotation beyond 60 deg/s unpaid, the same
      run turned slower in its evaluations (still faster than the cap: the discounted bonus at the full rotation pays
      for reaching it sooner) and dropped no less (speedcap_low_noise, the same section). Not yet run: UTD 8 (here UTD 2).
  drops:low_noise_variants/shield_low_noise:
    limit: "every drop came with the MPC in charge: the shield hands over states already lost"
    why: >-
      On every seed, every one of these drops came with the MPC in charge (each run's drops.md); the policy never
      dropped the prism while it acted. Most of them came after the schedule had stopped running the MPC, so in chunks
      the shield handed over when the twin predicted a drop, and most of those near the end of the rotation, early in
      the episode, while the object turned fast: the MPC could not save a grasp the plant had already begun to lose, or
      lost it within its chunk. Handing over to the safer of the MPC and a held command instead (shield.fallback=safer,
      seed 0: shield_safer_low_noise) repeated these drops step for step: the states the shield hands over are already
      lost on the plant. When the shield is warned, not what it hands over, is what limits this row; the shield's own
      limits in the long test are in its row below.
  speed_ratio:
    limit: "our MPC rotates faster than the paper's, so the same policy speed is a smaller multiple"
    why: >-
      Our MPC rotates faster than the paper's (extended evaluation), so the same policy speed is a smaller multiple.
  consecutive:
    limit: "episodic training never reaches the states after a full rotation"
    why: >-
      The first rotation after a reset almost never fails (last column of the consecutive table): the long test's
      drops come from the states after a full rotation, which episodic training never reaches. Continuous training
      episodes cut these drops most (with the paper's exploration and with low noise, 1 seed each), at a lower speed,
      while they raise the training drops (the low-noise variants section).
  consecutive_5:
    limit: "the learners that drop least (continuous episodes) are the slower ones"
    why: >-
      The learners that drop least in the long test are the ones trained on continuous episodes, and they are slower;
      slowness itself does not buy it: the learner slowed by the capped speed reward dropped more than any other low-noise learner. The
      low-noise learner with continuous episodes comes closest: above the speed, not near the drops. The learners
      trained behind the MPC safety shield drop far more without it than the same seeds trained without it, on two of
      the three seeds.
  shield:
    limit: "the twin warns too late, and no fallback saves most of the states it hands over"
    why: >-
      In every test that logged who was in charge, each drop came with the fallback in charge, never the policy (the
      shield table's policy / MPC / hold column). The shield predicts with the nominal twin, and by the time its
      look-ahead sees the object leave the hand the plant has often already lost it: most drops come within the chunk
      that follows, with the prism sliding out along the knuckle line (the tests' drops.csv: object_dy). No
      fallback saves most of those states. Holding the last command dropped more than the MPC's chunk and stalled more; the
      safer of the two by the twin dropped less on the same learner and plant seed (two learners), and it intervened
      no more often; training behind
      the shield with the safer fallback repeated the MPC fallback's drops step for step (the low-noise variants
      section). Intervening earlier, with a tighter drop radius in the look-ahead, handed over more often and dropped
      more. A second look-ahead on a twin at the gap's edges did not help either (experiments/shield_calibration).
      An earlier warning learned from the plant's own rollouts (the drop predictor, warned by column) fires well ahead
      of most held-out drops. With it the MPC's chunk kept control longer, and those tests dropped least of all and ran
      faster than the others; the safer fallback gained less from the warning and lost it with a longer chunk. The
      drops still came with the fallback in charge. Replaying plant drops from copies of the plant
      (experiments/fallback_oracle) bounds what a warning can buy with these fallbacks: warned ten steps ahead,
      a ten-step MPC chunk saves well under half of the drops, because the policy loses the object again once handed
      back, while the MPC kept in charge saves most. Two steps ahead, where the twin's look-ahead tends to warn, almost
      nothing saves them. What limits this row: the warning's lead, a policy that steers back into the states it
      dropped from once handed back, and the MPC's own drops from the states it is handed. The chunk lengths were
      compared on the evaluation plant seed, not chosen on calibration seeds, so the best of them is an optimistic
      figure. It helps most behind a learner that is already steady (the continuous low-noise learner).
  cylinder:
    limit: "guidance-only adaptation drops while it learns the new object, with no replay of the prism's data"
    why: >-
      Both learners rotate the cylinder before adapting (the adaptation table's transfer column; the low-noise one at
      20/20 without a drop). The drops come while guidance-only adaptation learns on the new object, with no replay of
      the prism's data; the low-noise run ended below its own transfer. Not yet tried: adapting with replay of the source
      run's buffer, or a shorter adaptation.
  reorientation:
    limit: "episodes that end without holding the goal (not drops); one seed each, UTD 2"
    why: >-
      The failures are episodes that end without holding the goal, not drops (the final evaluation's drops column).
      Low-noise exploration raised the success rate and cut the training drops (the reorientation section: two runs of
      the same pipeline, each with its own MPC data and pretraining); one seed each, UTD 2 instead of 8.
  ordering:
    limit: "No Guidance starts from a pretrained actor; Guidance Only never reaches 5/5 at UTD 2"
    why: >-
      No Guidance starts from a pretrained actor that already rotates, so it ranks second; Guidance Only learns from
      scratch with a quarter of the paper's updates and never reaches 5/5 (1 seed).
hypotheses:                   # the drop-gap hypothesis runs: the same start and seed, one setting changed each
  run_dir: runs/drop_hypotheses
  title: "Where the drops come from: one setting changed per run (full method, UTD 2, seed 0, 15 online minutes)"
  note: >-
    Each run starts from the paper-scale MPC data and pretrained learner of runs/paper (the demo's shipped learner) with
    the grid's UTD 2, seed 0, and changes one setting. One seed each, so a difference of a few drops is within what seeds
    differ by (the grid's three full-method seeds: the targets table).
  runs:
    baseline: the defaults (the paper's reward and actor warm-up)
    speedcap: rotation beyond 60 deg/s earns no reward (env.reward_speed_cap_deg_s=60; the paper's policy turns at 55)
    warmupgrad: the actor's warm-up counted in critic updates (optim.actor_warmup_unit=gradient_steps)
    shielded: >-
      collection behind the MPC safety shield (shield.enabled=true; 2 torch threads, the others 1); its MPC chunks are
      stored and counted as the MPC's
    std05: >-
      the policy collects at std 0.05 instead of the pretrained 0.3 (online.start_std=0.05): sampled at 0.3 the
      pretrained policy drops the prism in every plant episode (experiments/exploration_noise)
    std05_ent32: >-
      std 0.05 and SAC's target entropy at -32, the pretrained policy's entropy at that std (exploration=low_noise:
      online.start_std=0.05 sac.target_entropy=-32); at -16 the temperature raises the noise back to the entropy of std 0.135
  command: >-
    MINUTES=15 bash experiments/drop_hypotheses/drop_hypotheses.sh baseline speedcap warmupgrad;
    MINUTES=15 THREADS=2 bash experiments/drop_hypotheses/drop_hypotheses.sh shielded;
    MINUTES=15 bash experiments/drop_hypotheses/drop_hypotheses.sh std05;
    MINUTES=15 bash experiments/drop_hypotheses/drop_hypotheses.sh std05_ent32
