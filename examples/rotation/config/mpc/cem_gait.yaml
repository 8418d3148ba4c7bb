# The MPC: CEM over finger-gait primitives plus joint residuals on the nominal twin
# (torchrl_mpc.modules.make_allegro_mpc; the scripts pass the object, the task and the seed).
_target_: torchrl_mpc.modules.make_allegro_mpc
twin_timestep: 0.005          # twin physics step (s): 5 ms, 2.5x fewer steps than the plant's 2 ms for a little fidelity
horizon: 6                    # control steps planned (0.6 s)
num_samples: 24               # CEM candidates per iteration
num_elites: 4                 # candidates kept per iteration
iterations: 1                 # CEM iterations per control step (warm-started across steps)
alpha: 0.1                    # CEM smoothing of mean and std between iterations
std_init: 0.15                # initial sampling std, in units of the plan box
std_min: 0.03                 # floor of the sampling std
num_knots: 2                  # joint-residual knots over the horizon
residual_scale: 0.3           # residual bound (rad) around the gait's targets
direction: 1.0                # sign of the desired rotation about the object's local z (as the task's)
w_rotation: 10.0              # rotation task: cost per rad of predicted progress
target_speed_deg_s: 10.0      # rotation task: progress beyond this speed earns nothing (cautious demonstrator)
w_overspeed: 0.0              # rotation task: cost per rad of progress beyond that speed (0: it only stops paying)
w_heading: 20.0               # reorientation task: cost per rad of mean |heading error|
w_prior: 2.0                  # cost of a plan's squared distance from the default gait (units of the box)
grasp_tolerance: 0.02         # m from the rest position that costs nothing
w_position: 2000.0            # per m^2 of excess distance from the rest position
w_velocity: 5.0               # per (m/s)^2 of mean squared object speed
w_axial: 2000.0               # per m^2 of offset along the knuckle line (the object slides out sideways)
drop_penalty: 1000.0          # added to candidates predicted to drop
drop_radius: 0.10             # the task's drop rule (m from the palm centre)
nthread: 2                    # twin rollout threads
deadline_s: null              # plan time budget (s) from the tick's start: anytime CEM returns its best plan so far; null: fixed budget
sub_batch: 4                  # with deadline_s: candidates rolled out per batch, the step at which the search can stop
