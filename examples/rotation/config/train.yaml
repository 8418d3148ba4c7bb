# Stage 3: online SAC (10-critic ensemble) with mixed replay and MPC-guided collection.
defaults:
  - env: rotation             # config/env: the task and the plant
  - network: default          # config/network: the learner's networks
  - sac: default              # config/sac: SAC and the critic ensemble
  - mpc: cem_gait             # config/mpc: the MPC (hydra-instantiated)
  - shield: default           # config/shield: the MPC safety shield (off unless shield.enabled=true)
  - ablation: full            # full | no_pretrain | guidance_only | no_guidance | replay_only | rl_only
  - _self_
  - exploration: paper        # paper | low_noise: the online std and SAC's entropy target (config/exploration)
  - override hydra/job_logging: stdout  # log to the terminal, not to files under run_dir

run_dir: runs/rotation        # reads mpc_data/ and pretrain/, writes online/<ablation>_seed<seed>/
seed: 0                       # seeds the plant, the schedule's draws, the learner's init and sampling
run_name: ${ablation.name}_seed${seed}  # the run's folder under online/
resume: true                  # continue from the run's checkpoint when there is one
pretrain_dir: pretrain        # where P's learner is (<run_dir>/<pretrain_dir>/learner.pt)
init_checkpoint: null         # start from this learner (another run's checkpoint) instead of scratch/pretraining
viewer: null                  # train_online.py, train_async.py: a live view of the plants in rerun (pip install -e '.[viewer]'): null
                              # (none), spawn (a viewer window here), rerun+http://HOST:PORT/proxy (a running
                              # viewer), or a file path (headless: a recording, e.g. ${run_dir}/live.rrd; rerun FILE)

optim:
  actor_lr: 3.0e-4            # Adam, after the warm-up (paper)
  actor_warmup_updates: 200000  # linear lr warm-up of the actor (paper: "over 200k updates")
  critic_lr: 3.0e-5           # Adam for the 10 critics (paper)
  alpha_lr: 1.0e-4            # Adam for the SAC temperature

online:
  total_steps: 27000          # online env steps (27,000 = 45 simulated online minutes)
  frames_per_batch: 50        # env steps per collection batch (updates follow each batch)
  utd: 8                      # critic updates per env step (paper: 8)
  actor_every: 8              # one actor + alpha update per this many critic updates (REDQ / RLPD:
                              # once per env step at UTD 8); 1 updates the actor with every critic step
  batch_size: 256             # transitions per minibatch (paper)
  # start_std (set by config/exploration): reset the starting learner's constant std to this before online learning
  # (null: keep the pretrained one, pretrain.bc_std = the paper's 0.3)
  offline_ratio: 0.3          # share of each minibatch from the MPC buffer (when R is on)
  learning_starts: 256        # online rows needed before updates start when R is off
  replay_capacity: 1000000    # online buffer rows (paper: 1M)

schedule:                     # MPC guidance (when G is on): policy probability p0 -> 1 over K steps
  p0: 0.5                     # the policy's probability of a chunk at the start (paper)
  ramp_steps: 6000            # K (10 online minutes)
  chunk_length: 40            # L

eval:
  every_steps: 600            # evaluate every simulated online minute
  episodes: 5                 # policy-only episodes per evaluation (paper: 5)
  max_steps: 900              # 90 s
  keep_best: false            # also keep the learner of the best evaluation so far (success rate, then speed) as
                              # online/<run>/best.pt (evaluate.checkpoint=best.pt deploys it; not in the paper)

async_learning:               # train_async.py only: plants on the clock in their own processes, learner beside them
  plants: 1                   # plants (rigs) feeding the one learner, one TorchRL worker process each
  frames_per_batch: 10        # steps per transfer from a plant to the learner (10 = 1 s of robot time)
  publish_every_updates: 40   # push the actor's weights to the plants after this many critic updates
                              # (the learner caps itself at online.utd critic updates per collected step)
  learner_threads: 2          # torch intra-op threads of the learner process while no MPC plans
  learner_threads_with_mpc: 1 # ... while some plant's MPC plans (it ran in the last two ticks): its CEM rollouts use
                              # both cores while it plans, and a 2-thread learner beside it made it miss ticks
  learner_nice: 10            # the learner lowers its own scheduling priority once the plants run: on shared
                              # cores the control loop comes first, as a rig's real-time thread would
  mpc_deadline: 0.7           # with mpc.deadline_s null: the plants' MPC plans for at most this share of the control
                              # tick, from the tick's start (an anytime CEM: its best plan when the time is up), so
                              # one config stays on time on a slower or busier machine; null: the fixed budget
  utd_warning: 0.5            # warn at an evaluation when the updates per step since the last one fell below this
                              # share of online.utd (a learner starved by a busy machine; 0: never)
  backend: process            # where the plants run: process (one worker process each, on this machine) or ray (one
                              # Ray actor each, on a Ray cluster: docs/ray.md; needs pip install -e '.[ray]')
  ray_plant_resources: null   # backend=ray: the Ray resources each plant asks for (null: {num_cpus: 1}); e.g.
                              # '{num_cpus:1,resources:{rig:1}}' puts each plant on a node started with a rig resource

learner:
  device: cpu                 # cpu | cuda | cuda:N: networks, losses, optimisers and sampled batches live here;
                              # the plant's actor is a CPU copy, refreshed after every batch of updates
  replay_on_device: true      # the replay's rows on learner.device, so a CUDA learner samples without a host copy
                              # (online.replay_capacity rows in the device's memory); no effect with device=cpu
  compile: false              # torch.compile the update's steps (slow first updates; not with shield.risk_critic)
  matmul_dtype: float32       # float32 (the paper's) or bfloat16: the critics' hidden-layer matmuls in bfloat16 (fp32
                              # weights, LayerNorm, losses), faster on CPUs with AVX512-BF16 or AMX (refused on
                              # others, which would emulate it); benchmarks/learner.py times it, tests/test_learning_sac.py
                              # bounds its loss against fp32's
  threads: null               # train_online.py: the process's torch intra-op threads: null (torch's default), an
                              # integer, or auto (re-picked at every checkpoint by timing the update at 1, at torch's
                              # default and at all cores: on cores other processes share, one thread can be the
                              # faster; picks follow the load, so pin an integer for bit-exact reruns). train_async.py
                              # sets its own: async_learning.learner_threads
  cudagraphs: false           # record the update as CUDA graphs and replay them (CUDA only: an error with device=cpu;
                              # not with shield.risk_critic). The GPU path is unverified until scripts/gpu_check.sh
                              # has run on a machine with CUDA (docs/guide.md, "The learner on a GPU")

checkpoint_every_steps: 600   # online steps between checkpoint generations (1 simulated minute)
snapshot_steps: [12000]       # also keep the learner as it was at these online steps (20 min: extended evaluation)

logger:
  backend: csv                # csv | wandb (offline)

hydra:                        # hydra writes nothing: every output goes under run_dir, written by the script
  run:
    dir: .
  output_subdir: null
