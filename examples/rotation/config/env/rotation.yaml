# The task and the plant it runs on ("real world"), shared by every stage (each stage reads what it needs).
task: rotation                # rotation | reorientation (sets the observation size: 60 | 61)
obj: hex45                    # hex45 | hex35 | cylinder55
gap: hardware-like            # reality-gap preset of the plant: hardware-like | hardware-v2 | nominal | sim-dr | stress
max_steps: 900                # episode horizon (90 s at 10 Hz)
clock: lockstep               # online stage: lockstep (the plant waits for the learner, deterministic) | wall
                              # (its ticks run on the clock while the loop learns, so missed ticks are counted)
time_scale: 1.0               # wall clock only: 1 = real time, 4 = four times faster than real time
continuous: false             # online stage: true lets training episodes go on after each full rotation (psi
                              # restarts), so the policy also sees the states after a rotation; evaluation
                              # episodes always end at one rotation
reward_speed_cap_deg_s: null  # null: the paper's reward (20 per rad, no limit); a speed (deg/s): rotation
                              # beyond it earns nothing more (a hypothesis test of speed buying drops)
