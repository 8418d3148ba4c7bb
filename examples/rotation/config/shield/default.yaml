# The MPC safety shield (torchrl_mpc.modules.SafetyShield): each step the policy is played forward on the twin;
# when the object would leave the hand, the fallback (by default the MPC) takes over for a chunk.
enabled: false                # train_online.py, train_async.py: collect behind the shield (its MPC steps are stored as the MPC's);
                              # evaluate.py: run the consecutive-rotation (and time-to-fall) test a second time behind it
lookahead: 10                 # control steps the policy is played forward on the twin each step (1 s)
chunk_length: 10              # steps the fallback keeps control once a drop is predicted (1 s)
fallback: mpc                 # what takes over: mpc (the MPC's chunk), hold (the last joint command held), or
                              # safer (per step, the MPC's action or the hold, whichever the twin predicts keeps it)
drop_radius: null             # m from the palm centre that counts as a drop in the look-ahead (null: the task's 0.10)
edge_twin: null               # null: the look-ahead runs on the MPC's nominal twin only; a dict of twin parameters
                              # (e.g. {object_friction: 0.3, object_mass: 0.2, gain_scale: 0.6}, the gap's worst
                              # edges): a second look-ahead on that twin, a drop on either counts
drop_predictor: null          # null: the twin's look-ahead alone; a DropPredictor file (fit_drop_predictor.py; a
                              # relative path is under online/<run_name>/): where it warns, the fallback takes over
action_ema: null              # null: the policy's action is sent as it is; a weight beta in (0, 1]: the policy's steps
                              # send beta * action + (1 - beta) * the last command (an EMA, as DeXtreme smooths; 1: none),
                              # restarting from the MPC's last command after a chunk; the fallback's steps are not smoothed.
                              # The look-ahead judges the smoothed action; in training the replay stores it (the plant's)
# Safety that learns (all off by default: the paper's learner and the measured shield runs are unchanged).
learn_from_refusals: false    # the shield records the policy's refused action and the twin's outcome, and the learner
                              # stores each as a failure (refusal_reward, refusal_terminal) beside the MPC's step
                              # (needs enabled)
refusal_next_observation: predicted  # a refusal's next observation: predicted (the twin's, one step on) or same
refusal_reward: -5.0          # a refusal's reward (used with learn_from_refusals): a tenth of the task's drop
                              # penalty, the choice of experiments/safety_learning's collapse ablation (at the full
                              # penalty the shielded policy learned to stop rotating); null: the drop penalty (-50),
                              # a predicted drop counted as a drop (by the risk critic too), as before that choice
refusal_terminal: true        # a refusal ends its episode (its value: refusal_reward); false: it bootstraps from the
                              # twin's next observation (needs refusal_next_observation=predicted), a penalty on the
                              # refused action alone that leaves the value of where it leads to the real steps
refusal_causes: null          # which signals' refusals are stored as failures: a list of predictor, risk, lookahead
                              # (the signal that started the takeover); null: every one. The risk quantile's warnings
                              # fall on a fixed share of steps whatever the policy does: [lookahead] keeps the twin's
                              # predicted drops alone
risk_critic: false            # train a risk critic (RiskCriticLoss: the discounted drop probability) beside SAC
risk_gamma: 0.9               # its discount: how far ahead a drop counts (0.9: a drop 10 steps ahead counts 0.35)
risk_lr: 3.0e-4               # its Adam learning rate
risk_actor_weight: 0.0        # > 0: the actor's loss adds this times the risk of its actions (needs risk_critic)
risk_budget: null             # a drop probability in (0, 1): a Lagrange multiplier, learned, adds to risk_actor_weight
                              # while the actor's actions are riskier than this on average (needs risk_critic)
risk_threshold: null          # a drop probability in (0, 1): the shield takes over where the risk critic's value of
                              # the proposed action is above it (needs risk_critic and enabled; train_online.py and
                              # evaluate.py, which loads the run's risk critic); null: no risk warning. With
                              # learn_from_refusals too, its own warnings become failures it learns from
risk_quantile: null           # instead of risk_threshold: a quantile q in (0, 1); the shield takes over where the risk is
                              # above the q-quantile of the risks it scored over its last risk_window steps (about
                              # 1 - q of the steps warn, whatever the critic's level on this plant); null: no such warning
risk_window: 2000             # steps the quantile is taken over (200 s at 10 Hz); no quantile warning before it is full
