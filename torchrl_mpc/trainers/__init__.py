"""The online stage as library code: one learner, two drivers.

- :class:`OnlineLearner`: ensemble SAC on a mixed replay, its optimisers, counters (steps, drops and
  missed ticks per controller), random states and a crash-safe checkpoint;
- :class:`OnlineRun`: what a run keeps on disk beside it (the evaluation curve, drop rows, checkpoint
  generations, snapshots) and when;
- :class:`LockstepRunner`: collect, learn, repeat on one plant that waits (bit-exact, resumable);
- :class:`AsyncRunner`: plants in worker processes that never wait, the learner beside them (a rig's way);
- :class:`ThreadTuner`: the learner's thread count, picked by timing its update on this machine now.

Both drivers collect through :class:`~torchrl_mpc.collectors.ScaffoldedCollector` and accept a
:class:`~torchrl_mpc.modules.SafetyShield` as the acting policy. ``examples/rotation/train_online.py`` and
``train_async.py`` build the parts from a config and call one of them.
"""
from torchrl_mpc.trainers.asynchronous import AsyncRunner, MPCActivity, PlantStats
from torchrl_mpc.trainers.fingerprint import check_fingerprint
from torchrl_mpc.trainers.lockstep import LockstepRunner
from torchrl_mpc.trainers.online_learner import ONLINE_EPISODE_OFFSET, OnlineLearner
from torchrl_mpc.trainers.online_run import Evaluate, OnlineRun
from torchrl_mpc.trainers.rng_state import rng_state, set_rng_state
from torchrl_mpc.trainers.run_dir import prepare_run_dir
from torchrl_mpc.trainers.thread_tuning import ThreadTuner, fastest_num_threads
from torchrl_mpc.trainers.stop_signals import (StopRequested, disarm_sigterm, interrupted, restore_default_sigint,
                                               sigint_ignored, stop_on_sigterm)

__all__ = ["AsyncRunner", "Evaluate", "LockstepRunner", "MPCActivity", "ONLINE_EPISODE_OFFSET", "OnlineLearner",
           "OnlineRun", "PlantStats", "StopRequested", "check_fingerprint", "disarm_sigterm", "interrupted",
           "ThreadTuner", "fastest_num_threads", "prepare_run_dir", "restore_default_sigint", "rng_state", "set_rng_state",
           "sigint_ignored", "stop_on_sigterm"]
