"""Factories shared by the rotation pipeline's stage scripts (``make_*(cfg)``, as in TorchRL's sota scripts)."""
from __future__ import annotations

import math
import os
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # quiet TorchRL's storage INFO lines

import torch
from hydra.utils import instantiate
from omegaconf import ListConfig
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_mpc.data import check_refusal_causes
from torchrl_mpc.envs import make_env
from torchrl_mpc.keys import CONTROLLER_KEY, TRANSITION_KEYS
from torchrl_mpc.modules import MPCPolicy, RunningQuantile, SafetyShield
from torchrl_mpc.persistence import load_mpc_buffer, mpc_dataset_path, write_json  # noqa: F401  (stage scripts import them from here)
from torchrl_mpc.runtime import cpu_has_bf16_matmuls


def make_train_env(cfg, seed_offset: int = 0, continuous: bool = False, on_clock: bool = False):
    """The plant as the task's TorchRL env; ``continuous`` (rotation only) lets episodes go on after a rotation;
    ``on_clock`` gives it ``env.clock`` and ``env.time_scale`` (evaluation plants stay in lockstep)."""
    kwargs = dict(continuous=True) if continuous else {}
    if cfg.env.get("reward_speed_cap_deg_s") is not None:
        kwargs.update(reward_speed_cap_deg_s=cfg.env.reward_speed_cap_deg_s)
    if on_clock and cfg.env.get("clock", "lockstep") != "lockstep":
        kwargs.update(clock=cfg.env.clock, time_scale=cfg.env.time_scale)
    return make_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, seed=cfg.seed + seed_offset,
                    max_episode_steps=cfg.env.max_steps, **kwargs)


def make_mpc(cfg, obj=None, **overrides) -> MPCPolicy:
    """The MPC of ``config/mpc`` (hydra-instantiated) for the run's task, on the nominal twin of ``obj``
    (default ``env.obj``), seeded with the run's seed; ``overrides`` replace config/mpc's settings."""
    return instantiate(cfg.mpc, twin=obj or cfg.env.obj, task=cfg.env.task, seed=cfg.seed, **overrides)


def make_shield(cfg, actor, mpc: MPCPolicy | None = None, risk_network=None) -> SafetyShield:
    """The MPC safety shield of ``config/shield`` around ``actor`` (with ``mpc``, or the run's MPC); with
    ``shield.risk_threshold`` or ``shield.risk_quantile`` it warns on ``risk_network`` (the learner's risk critic,
    which it needs)."""
    settings = dict(shield_settings(cfg), drop_predictor=shield_predictor_path(cfg))
    if risk_warning(cfg):
        if risk_network is None:
            raise ValueError("shield.risk_threshold and shield.risk_quantile warn on the run's risk critic, which this "
                             "stage does not have "
                             "(train_online.py and evaluate.py give it; train_async.py's plants would keep the one "
                             "they started with)")
        settings.update(risk_critic=risk_network)
    if "risk_quantile" in settings:
        check_one_risk_rule(cfg)  # evaluate.py builds a shield without check_safety_config
        settings["risk_threshold"] = RunningQuantile(settings.pop("risk_quantile"), window=settings.pop("risk_window"))
    return SafetyShield(actor, mpc if mpc is not None else make_mpc(cfg), **settings)


def risk_warning(cfg) -> bool:
    """Whether the shield warns on the risk critic (``shield.risk_threshold`` or ``shield.risk_quantile``)."""
    return cfg.shield.get("risk_threshold") is not None or cfg.shield.get("risk_quantile") is not None


def shield_predictor_path(cfg) -> Path | None:
    """``shield.drop_predictor`` as a path; a relative one names a file of the run (fit_drop_predictor.py's output)."""
    if not cfg.shield.get("drop_predictor"):
        return None
    path = Path(cfg.shield.drop_predictor)
    return path if path.is_absolute() else Path(cfg.run_dir) / "online" / cfg.run_name / path


# config/shield's settings that are the learner's, not the shield's (issue 29: the shield's data for the learner).
SHIELD_LEARNER_KEYS = ("learn_from_refusals", "refusal_next_observation", "refusal_reward", "refusal_causes",
                       "refusal_terminal",
                       "risk_critic", "risk_gamma", "risk_lr", "risk_actor_weight", "risk_budget", "risk_threshold",
                       "risk_quantile", "risk_window")


def shield_settings(cfg) -> dict:
    """``config/shield`` as :class:`SafetyShield` keyword arguments (``enabled`` says whether a stage uses it;
    ``learn_from_refusals`` makes the shield record its refusals; :func:`make_shield` adds the risk critic and makes
    ``risk_quantile`` and ``risk_window``, recorded here as they are, the shield's ``RunningQuantile``)."""
    from omegaconf import OmegaConf

    settings = OmegaConf.to_container(cfg.shield)
    out = {k: v for k, v in settings.items() if k != "enabled" and k not in SHIELD_LEARNER_KEYS}
    if settings.get("learn_from_refusals"):
        out.update(record_refused=True, observation_dim=_observation_dim(cfg))
    if settings.get("risk_threshold") is not None:
        out.update(risk_threshold=settings["risk_threshold"])
    if settings.get("risk_quantile") is not None:  # make_shield turns these two into the shield's RunningQuantile
        out.update(risk_quantile=settings["risk_quantile"], risk_window=settings["risk_window"])
    return out


def _observation_dim(cfg) -> int:
    from torchrl_mpc.envs import TASKS

    return TASKS[cfg.env.task].obs_dim


def check_one_risk_rule(cfg) -> None:
    """``shield.risk_threshold`` and ``shield.risk_quantile`` are two rules for one warning: at most one is set."""
    if cfg.shield.get("risk_threshold") is not None and cfg.shield.get("risk_quantile") is not None:
        raise ValueError("shield.risk_threshold and shield.risk_quantile are two rules for the same warning: set one "
                         "of them, the other null")


def check_safety_config(cfg) -> None:
    """``config/shield``'s learning settings: in range, and each with what it needs."""
    sh = cfg.shield
    for key in ("learn_from_refusals", "risk_critic", "refusal_terminal"):
        if not isinstance(sh[key], bool):
            raise ValueError(f"shield.{key}={sh[key]!r} is not allowed: it must be true or false")
    if sh.refusal_next_observation not in ("predicted", "same"):
        raise ValueError(f"shield.refusal_next_observation={sh.refusal_next_observation!r} is not allowed: it must be "
                         "predicted or same")
    if not sh.refusal_terminal and sh.refusal_next_observation != "predicted":
        raise ValueError("shield.refusal_terminal=false bootstraps from the twin's next observation: set "
                         f"shield.refusal_next_observation=predicted (got {sh.refusal_next_observation})")
    if sh.get("refusal_reward") is not None:  # used with learn_from_refusals only, as refusal_next_observation
        require(cfg, "shield.refusal_reward", float, math.isfinite, "a finite number (a refusal's reward), or null")
    causes = sh.get("refusal_causes")
    try:
        check_refusal_causes(None if causes is None else list(causes) if isinstance(causes, ListConfig) else causes)
    except ValueError as error:
        raise ValueError(f"shield.refusal_causes={causes!r} is not allowed: {error}") from None
    if causes is not None and not sh.learn_from_refusals:
        raise ValueError("shield.refusal_causes chooses which refusals become failures: set "
                         "shield.learn_from_refusals=true")
    require(cfg, "shield.risk_gamma", float, lambda v: 0 <= v < 1, "a discount in [0, 1)")
    require(cfg, "shield.risk_lr", float, lambda v: v > 0, "a number > 0")
    require(cfg, "shield.risk_actor_weight", float, lambda v: v >= 0, "a number >= 0")
    for key in ("risk_threshold", "risk_budget"):
        if sh[key] is not None:
            require(cfg, f"shield.{key}", float, lambda v: 0 < v < 1, "a probability in (0, 1), or null")
    if sh.get("risk_quantile") is not None:
        require(cfg, "shield.risk_quantile", float, lambda v: 0 < v < 1, "a quantile in (0, 1), or null")
        require(cfg, "shield.risk_window", int, lambda v: v >= 1, "a number of steps >= 1")
        check_one_risk_rule(cfg)
    if sh.learn_from_refusals and not sh.enabled:
        raise ValueError("shield.learn_from_refusals learns from the shield's refusals: set shield.enabled=true")
    if (sh.risk_actor_weight > 0 or risk_warning(cfg) or sh.risk_budget is not None) and not sh.risk_critic:
        raise ValueError("shield.risk_actor_weight, shield.risk_budget, shield.risk_threshold and shield.risk_quantile "
                         "use the risk critic: set shield.risk_critic=true")
    if risk_warning(cfg) and not sh.enabled:
        raise ValueError("shield.risk_threshold and shield.risk_quantile are the shield's warning: set "
                         "shield.enabled=true")
    if sh.get("action_ema") is not None:
        require(cfg, "shield.action_ema", float, lambda v: 0 < v <= 1,
                "the new action's weight in (0, 1] (1: no smoothing), or null")
        if not sh.enabled:
            raise ValueError("shield.action_ema smooths the actions the shield sends: set shield.enabled=true")


def make_buffer(capacity: int, batch_size: int | None = None, sampler=None) -> ReplayBuffer:
    # A plain ReplayBuffer: a TensorDictReplayBuffer would store an extra "index" key, and the
    # offline and online buffers must hold identical keys.
    return ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=batch_size, sampler=sampler)


def select_transitions(td: TensorDictBase) -> TensorDictBase:
    return td.select(*TRANSITION_KEYS, strict=True)


def label_episode(td: TensorDictBase, *, controller: int, episode_id: int) -> TensorDictBase:
    """Tag one episode's transitions with who acted, its id and its (RL) return."""
    steps = td.shape[-1]
    td.set(CONTROLLER_KEY, torch.full((steps,), controller, dtype=torch.int64))
    td.set("episode_id", torch.full((steps,), episode_id, dtype=torch.int64))
    td.set("episode_return", td["next", "reward"].sum().expand(steps).clone().reshape(steps))
    return td


# -- learner ----------------------------------------------------------------------------------
def make_learner(cfg, action_dim: int = 16, *, matmul_dtype: torch.dtype | None = None):
    """Actor, critic ensemble and the online SAC loss (which owns critics, targets and alpha).

    The observation size is the task's (``cfg.env.task``: 60 for rotation, 61 with the reorientation goal);
    ``matmul_dtype`` is the loss's (:func:`learner_matmul_dtype`).
    """
    from torchrl_mpc.envs import TASKS
    from torchrl_mpc.modules import make_actor, make_critic
    from torchrl_mpc.objectives import EnsembleSACLoss

    observation_dim = TASKS[cfg.env.task].obs_dim
    torch.manual_seed(cfg.seed)
    n = cfg.network
    actor = make_actor(observation_dim, action_dim, num_cells=tuple(n.num_cells))
    critic = make_critic(observation_dim, action_dim, num_cells=tuple(n.num_cells), ensemble_size=n.ensemble_size)
    s = cfg.sac
    loss = EnsembleSACLoss(actor, critic, gamma=s.gamma, tau=s.tau, alpha_init=s.alpha_init,
                           target_entropy=s.target_entropy, sub_sample_len=s.sub_sample_len, matmul_dtype=matmul_dtype)
    return actor, loss


def make_risk_loss(cfg, actor, action_dim: int = 16):
    """The risk critic of ``shield.risk_*`` (a :class:`~torchrl_mpc.objectives.RiskCriticLoss` on a one-member
    critic of the learner's width), telling drops in the replay by the task's drop penalty."""
    from torchrl_mpc.envs.task import HandTaskEnv
    from torchrl_mpc.modules import make_critic
    from torchrl_mpc.objectives import RiskCriticLoss

    network = make_critic(_observation_dim(cfg), action_dim, num_cells=tuple(cfg.network.num_cells), ensemble_size=1,
                          out_key="risk_logit")
    return RiskCriticLoss(network, actor, gamma=cfg.shield.risk_gamma, tau=cfg.sac.tau,
                          failure_reward=HandTaskEnv.drop_penalty, risk_budget=cfg.shield.get("risk_budget"))


def evaluate_task(cfg, env, policy, *, episodes: int, max_steps: int, until_successes: int | None = None,
                  drop_log=None, online_step: int = 0) -> dict:
    """The task's evaluation protocol: full rotations (rotation) or goal reaching (reorientation); each drop
    a row of ``drop_log`` (a ``DropLog``), if given, at ``online_step``."""
    from torchrl_mpc.evaluation import evaluate_reorientation, evaluate_rotation

    evaluate = evaluate_rotation if cfg.env.task == "rotation" else evaluate_reorientation
    return evaluate(env, policy, episodes=episodes, max_steps=max_steps, until_successes=until_successes,
                    drop_log=drop_log, online_step=online_step)


def make_logger(cfg, out_dir: Path, name: str):
    """A TorchRL logger: CSV files (``<out_dir>/logs/<name>/scalars/*.csv``) or an offline wandb run."""
    from torchrl.record.loggers import CSVLogger, WandbLogger

    backend = cfg.logger.backend
    if backend == "csv":
        return CSVLogger(exp_name=name, log_dir=str(Path(out_dir) / "logs"))
    if backend == "wandb":
        return WandbLogger(exp_name=name, offline=True, save_dir=str(Path(out_dir) / "logs"), project="torchrl_mpc")
    raise ValueError(f"logger.backend must be 'csv' or 'wandb', got {backend!r}")


def fingerprint(cfg, keys=("network", "sac")) -> dict:
    """The settings a checkpoint must share with the run that loads it (``online.total_steps`` may grow)."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    out = {}
    for key in keys:
        value = cfg[key]
        out[key] = OmegaConf.to_container(value) if isinstance(value, (DictConfig, ListConfig)) else value
    if "online" in out:
        out["online"].pop("total_steps")
    return out


def require(cfg, key: str, kind: type, check, allowed: str) -> None:
    """Raise a ``ValueError`` naming ``key``, its value and what is ``allowed`` unless it is a ``kind`` that passes ``check``.

    ``kind`` is ``int`` or ``float`` (an int is a float here; a bool is neither).
    """
    from omegaconf import OmegaConf

    value = OmegaConf.select(cfg, key)
    kinds = (int, float) if kind is float else (kind,)
    if isinstance(value, bool) or not isinstance(value, kinds) or not check(value):
        raise ValueError(f"{key}={value!r} is not allowed: it must be {allowed}")


# -- the online stage (train_online.py, train_async.py) ------------------------------------------
# Everything that defines an online run: a checkpoint resumes only a run with the same values
# (``online.total_steps`` may grow).
RESUME_KEYS = ("seed", "network", "sac", "optim", "ablation", "online", "schedule", "env", "mpc", "shield", "eval",
               "checkpoint_every_steps")
# Settings that earlier versions had and this one dropped (hypotheses that did not help; experiments/collapse
# and experiments/actor_delay reproduce them from the commit that still had them), with the value that
# reproduces today's behaviour: a checkpoint written at that value still resumes.
RETIRED = dict(online=dict(mpc_anchor_weight=0.0, mpc_anchor_steps=None, actor_delay_steps=0),
               optim=dict(actor_warmup_unit="actor_updates"))
# Settings added since, with the value that behaves as before they existed: a checkpoint without them resumes.
INTRODUCED = dict(mpc=dict(deadline_s=None, sub_batch=4, w_overspeed=0.0), async_learning=dict(async_learning=dict(
    utd_warning=0.5, backend="process", ray_plant_resources=None, mpc_deadline=None)))
INTRODUCED["eval"] = dict(keep_best=False)
# Issue 29's safety learning (config/shield), off as before it existed.
REFUSAL_KEYS = ("refusal_next_observation", "refusal_reward", "refusal_causes",  # used with learn_from_refusals only
                "refusal_terminal")
INTRODUCED["shield"] = dict(learn_from_refusals=False, refusal_next_observation="predicted", refusal_reward=None,
                            refusal_causes=None, refusal_terminal=True,
                            risk_critic=False,
                            risk_gamma=0.9, risk_lr=3.0e-4, risk_actor_weight=0.0, risk_budget=None,
                            risk_threshold=None, action_ema=None, risk_quantile=None, risk_window=2000)


def resume_fingerprint(cfg, runner: str = "lockstep") -> dict:
    """What a resumed run must share with its checkpoint, including where its learner started from."""
    out = dict(fingerprint(cfg, RESUME_KEYS), start=dict(init_checkpoint=cfg.init_checkpoint,
                                                           pretrain_dir=cfg.pretrain_dir))
    if not out["shield"].get("learn_from_refusals"):
        # the refusals' settings change nothing then: fingerprinted at their neutral values, a checkpoint resumes
        # whatever its defaults were (refusal_reward's moved from null to a tenth of the drop penalty)
        out["shield"].update({key: INTRODUCED["shield"][key] for key in REFUSAL_KEYS})
    if runner == "async":
        out.update(runner="async", async_learning=fingerprint(cfg, ("async_learning",)))
    return out


def learner_device(cfg) -> torch.device:
    """``learner.device`` as a torch device; a CUDA device that this machine lacks is a clear error."""
    name = str(cfg.learner.device)
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"learner.device={name!r} is not a device: use cpu, cuda or cuda:N") from err
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"learner.device={name!r} is not supported: use cpu, cuda or cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"learner.device={name!r} but this machine has no usable CUDA device (torch "
                             f"{torch.__version__}, torch.cuda.is_available() is False): use learner.device=cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"learner.device={name!r} but only {torch.cuda.device_count()} CUDA device(s) exist")
    return device


def learner_options(cfg) -> dict:
    """``learner.compile``/``learner.cudagraphs`` as :class:`~torchrl_mpc.trainers.OnlineLearner` keywords, checked
    (booleans; CUDA graphs only on a CUDA device; neither with the risk critic, which they do not cover)."""
    from omegaconf import OmegaConf

    options = {}
    for key, keyword in (("learner.compile", "compile_update"), ("learner.cudagraphs", "cudagraphs")):
        value = OmegaConf.select(cfg, key, default=False)
        if not isinstance(value, bool):
            raise ValueError(f"{key}={value!r} is not allowed: it must be true or false")
        options[keyword] = value
    device = learner_device(cfg)
    if options["cudagraphs"] and device.type != "cuda":
        raise ValueError(f"learner.cudagraphs=true records the update as CUDA graphs: it needs learner.device=cuda "
                         f"(got learner.device={str(cfg.learner.device)!r}); use learner.cudagraphs=false on CPU")
    if (options["compile_update"] or options["cudagraphs"]) and cfg.shield.risk_critic:
        raise ValueError("learner.compile and learner.cudagraphs cover the SAC update only: turn them off with "
                         "shield.risk_critic=true")
    return options


MATMUL_DTYPES = dict(float32=None, bfloat16=torch.bfloat16)


def learner_matmul_dtype(cfg) -> torch.dtype | None:
    """``learner.matmul_dtype`` as :class:`~torchrl_mpc.objectives.EnsembleSACLoss`'s ``matmul_dtype``, checked
    (``float32``, the paper's, or ``bfloat16``: the critics' hidden-layer matmuls in bfloat16). A CPU learner
    without bfloat16 matmul units (AVX512-BF16 or AMX) would emulate them, far slower: that is refused."""
    from omegaconf import OmegaConf

    name = OmegaConf.select(cfg, "learner.matmul_dtype", default="float32")
    if name not in MATMUL_DTYPES:
        raise ValueError(f"learner.matmul_dtype={name!r} is not allowed: it must be one of {sorted(MATMUL_DTYPES)}")
    dtype = MATMUL_DTYPES[name]
    if dtype is torch.bfloat16 and learner_device(cfg).type == "cpu" and not cpu_has_bf16_matmuls():
        raise ValueError("learner.matmul_dtype=bfloat16 on this CPU would emulate bfloat16 matmuls (it has neither "
                         "AVX512-BF16 nor AMX), making the update far slower: use learner.matmul_dtype=float32")
    return dtype


def learner_threads(cfg) -> int | str | None:
    """``learner.threads`` as :class:`~torchrl_mpc.trainers.LockstepRunner`'s ``num_threads``, checked: null, an
    integer >= 1 or ``auto`` (only on a CPU learner: it times the CPU update)."""
    from omegaconf import OmegaConf

    value = OmegaConf.select(cfg, "learner.threads", default=None)
    if value is None:
        return None
    if value == "auto":
        if learner_device(cfg).type != "cpu":
            raise ValueError(f"learner.threads=auto times a CPU learner's update; with learner.device="
                             f"{str(cfg.learner.device)!r} give an integer or null")
        return value
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"learner.threads={value!r} is not allowed: it must be null, an integer >= 1 or auto")
    return value


def replay_device(cfg) -> torch.device | None:
    """Where the replay's rows live: ``learner.device`` with ``learner.replay_on_device`` (off CPU), else as built."""
    from omegaconf import OmegaConf

    on_device = OmegaConf.select(cfg, "learner.replay_on_device", default=False)
    if not isinstance(on_device, bool):
        raise ValueError(f"learner.replay_on_device={on_device!r} is not allowed: it must be true or false")
    device = learner_device(cfg)
    return device if on_device and device.type != "cpu" else None


def refuse_added_keys(cfg) -> None:
    """Refuse ``+key=value`` on the command line: hydra adds such a key silently, so a typo
    (``+chekpoint_every_steps=5``) would run with the setting it meant to change left as it was."""
    import difflib

    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    if not HydraConfig.initialized():
        return
    added = [o for o in HydraConfig.get().overrides.task if o.startswith("+")]
    known = [k for k in _flat_keys(OmegaConf.to_container(cfg, resolve=False))
             if k not in {o.lstrip("+").split("=", 1)[0] for o in added}]  # the added keys are in cfg too
    for override in added:
        key = override.lstrip("+").split("=", 1)[0]
        close = difflib.get_close_matches(key, known, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ValueError(f"{override!r} adds a key that config/train.yaml does not have: {key}{hint}. "
                         "Set existing keys without '+'")


def _flat_keys(tree, prefix=""):
    for key, value in tree.items():
        name = f"{prefix}{key}"
        yield name
        if isinstance(value, dict):
            yield from _flat_keys(value, f"{name}.")


def check_env_config(cfg) -> None:
    """The task, object and plant preset exist (before any file is written)."""
    from omegaconf import OmegaConf

    from torchrl_mpc.envs import OBJECTS, PRESETS, TASKS

    for key, allowed in (("env.task", TASKS), ("env.obj", OBJECTS), ("env.gap", PRESETS)):
        value = OmegaConf.select(cfg, key)
        if not isinstance(value, str) or value not in allowed:
            raise ValueError(f"{key}={value!r} is not allowed: it must be one of {sorted(allowed)}")
    require(cfg, "run_name", str, lambda v: bool(v) and "/" not in v,
            "a folder name (a string without '/'; quote names hydra reads as numbers: run_name=\"'123'\")")


def check_train_config(cfg, run_dir: Path) -> None:
    """Fail before any long work: added keys, bad types, bad schedule, bad ratio, bad device, missing inputs."""
    from torchrl_mpc.collectors import ChunkSchedule

    refuse_added_keys(cfg)
    check_env_config(cfg)
    check_safety_config(cfg)
    learner_options(cfg)
    learner_threads(cfg)
    learner_matmul_dtype(cfg)
    replay_device(cfg)
    ChunkSchedule(p0=cfg.schedule.p0, ramp_steps=cfg.schedule.ramp_steps, chunk_length=cfg.schedule.chunk_length)
    o, a = cfg.online, cfg.ablation
    require(cfg, "online.offline_ratio", float, lambda v: 0.0 <= v < 1.0, "a number in [0, 1)")
    for key in ("online.total_steps", "online.frames_per_batch", "online.batch_size", "online.actor_every",
                "online.replay_capacity", "checkpoint_every_steps", "eval.every_steps", "eval.episodes",
                "eval.max_steps", "env.max_steps"):
        require(cfg, key, int, lambda v: v >= 1, "an integer >= 1")
    require(cfg, "online.utd", int, lambda v: v >= 0, "an integer >= 0")
    require(cfg, "online.learning_starts", int, lambda v: v >= 0, "an integer >= 0")
    require(cfg, "seed", int, lambda v: True, "an integer")
    for key in ("optim.actor_lr", "optim.critic_lr", "optim.alpha_lr"):
        require(cfg, key, float, lambda v: v > 0, "a number > 0")
    require(cfg, "optim.actor_warmup_updates", int, lambda v: v >= 0, "an integer >= 0")
    if not isinstance(cfg.eval.keep_best, bool):
        raise ValueError(f"eval.keep_best={cfg.eval.keep_best!r} is not allowed: it must be true or false")
    if any(k % o.frames_per_batch for k in cfg.snapshot_steps):
        raise ValueError(f"snapshot_steps {list(cfg.snapshot_steps)} must be multiples of online.frames_per_batch "
                         f"({o.frames_per_batch}): snapshots are taken between collection batches")
    if cfg.checkpoint_every_steps % o.frames_per_batch:
        raise ValueError(f"checkpoint_every_steps ({cfg.checkpoint_every_steps}) must be a multiple of "
                         f"online.frames_per_batch ({o.frames_per_batch}): checkpoints are taken between batches")
    if o.total_steps % o.frames_per_batch:
        raise ValueError(f"online.total_steps ({o.total_steps}) must be a multiple of online.frames_per_batch "
                         f"({o.frames_per_batch}): the run collects whole batches")
    if cfg.env.clock not in ("lockstep", "wall"):
        raise ValueError(f"env.clock={cfg.env.clock!r} is not allowed: it must be lockstep or wall")
    require(cfg, "env.time_scale", float, lambda v: v > 0, "a number > 0 (1 = real time)")
    if cfg.env.continuous and cfg.env.task != "rotation":
        raise ValueError(f"env.continuous applies to the rotation task only, env.task is {cfg.env.task!r}")
    if o.start_std is not None:
        require(cfg, "online.start_std", float, lambda v: 1e-5 <= v <= 5, "a std in [1e-5, 5] or null")
    if a.replay or a.pretrain:
        mpc_dataset_path(run_dir)  # raises with the command to run when the dataset is missing
    if cfg.init_checkpoint:
        if a.pretrain:
            raise ValueError("init_checkpoint and ablation.pretrain both choose the starting learner: use one of them")
        if not Path(cfg.init_checkpoint).exists():
            raise FileNotFoundError(f"init_checkpoint {cfg.init_checkpoint} does not exist")
    elif a.pretrain and not (run_dir / cfg.pretrain_dir / "learner.pt").exists():
        raise FileNotFoundError(f"ablation {a.name!r} starts from {run_dir / cfg.pretrain_dir / 'learner.pt'}: "
                                f"run pretrain.py pretrain_dir={cfg.pretrain_dir} first")


def start_learner(cfg, run_dir: Path, actor, sac_loss) -> None:
    """Load the run's starting learner into ``actor``/``sac_loss``: the pretrained one for P, or
    ``init_checkpoint`` (another run's, e.g. to adapt to a new object); from scratch otherwise."""
    from torchrl_mpc.modules import set_constant_std
    from torchrl_mpc.persistence import apply_learner_state, load_learner_file
    from torchrl_mpc.trainers import check_fingerprint

    if cfg.init_checkpoint:
        start_from = Path(cfg.init_checkpoint)
    elif cfg.ablation.pretrain:
        start_from = run_dir / cfg.pretrain_dir / "learner.pt"
    else:
        return
    state = load_learner_file(start_from)
    # The target entropy is the online stage's own: pretraining never uses it, so a starting learner may differ there.
    saved = state.get("config", {})
    saved = dict(saved, sac=dict(saved["sac"], target_entropy=cfg.sac.target_entropy)) if "sac" in saved else saved
    check_fingerprint(saved, fingerprint(cfg), start_from)
    target_entropy = sac_loss.target_entropy.clone()  # this run's (the loaded state holds the starting learner's)
    apply_learner_state(state, source=str(start_from), actor=actor, sac_loss=sac_loss)
    sac_loss.target_entropy.copy_(target_entropy)
    if cfg.online.get("start_std") is not None:
        # The exploration noise the online stage starts with (the pretrained learner's constant std otherwise).
        set_constant_std(actor, float(cfg.online.start_std))


def make_replay(cfg, offline):
    """The online replay, mixed with the fixed MPC buffer ``offline`` when R is on."""
    from torchrl_mpc.data import MixedReplayBuffer

    a, o = cfg.ablation, cfg.online
    return MixedReplayBuffer(offline if a.replay else None, offline_ratio=o.offline_ratio if a.replay else 0.0,
                             batch_size=o.batch_size, online_capacity=o.replay_capacity,
                             min_online=None if a.replay else o.learning_starts, device=replay_device(cfg))


def make_online_learner(cfg, run_dir: Path, offline, *, start: bool):
    """The online stage's :class:`~torchrl_mpc.trainers.OnlineLearner`; ``start`` loads its starting learner
    (pretrained, ``init_checkpoint`` or none; a resumed run gets its state from the checkpoint instead)."""
    from torchrl_mpc.envs.task import HandTaskEnv
    from torchrl_mpc.trainers import OnlineLearner

    actor, loss = make_learner(cfg, matmul_dtype=learner_matmul_dtype(cfg))
    if start:
        start_learner(cfg, run_dir, actor, loss)
    o, opt, sh = cfg.online, cfg.optim, cfg.shield
    risk = make_risk_loss(cfg, actor) if sh.risk_critic else None  # a resumed run gets its state from the checkpoint
    return OnlineLearner(actor, loss, make_replay(cfg, offline), actor_lr=opt.actor_lr, critic_lr=opt.critic_lr,
                         alpha_lr=opt.alpha_lr, actor_warmup_updates=opt.actor_warmup_updates,
                         actor_every=o.actor_every, utd=o.utd, device=learner_device(cfg),
                         learn_from_refusals=bool(sh.enabled and sh.learn_from_refusals),
                         refusal_next_observation=sh.refusal_next_observation, refusal_terminal=sh.refusal_terminal,
                         refusal_reward=(HandTaskEnv.drop_penalty if sh.get("refusal_reward") is None
                                         else float(sh.refusal_reward)),
                         refusal_causes=None if sh.get("refusal_causes") is None else list(sh.refusal_causes),
                         risk_loss=risk, risk_lr=sh.risk_lr,
                         risk_actor_weight=sh.risk_actor_weight, **learner_options(cfg))


def make_schedule(cfg):
    """The MPC guidance's chunk schedule of ``config/train.yaml``'s ``schedule``."""
    from torchrl_mpc.collectors import ChunkSchedule

    s = cfg.schedule
    return ChunkSchedule(p0=s.p0, ramp_steps=s.ramp_steps, chunk_length=s.chunk_length)


def make_evaluation(cfg):
    """The periodic evaluation: ``eval.episodes`` policy-only episodes on a plant of its own, seeded by the
    online step so that a resumed run evaluates the same episodes."""
    eval_env = make_train_env(cfg, seed_offset=10_000)  # its own plant: eval never touches training counters

    def evaluate(policy, *, online_step: int, drop_log=None) -> dict:
        eval_env.set_seed(cfg.seed + 10_000 + online_step)
        return evaluate_task(cfg, eval_env, policy, episodes=cfg.eval.episodes, max_steps=cfg.eval.max_steps,
                             drop_log=drop_log, online_step=online_step)

    return evaluate


# eval.keep_best ranks the evaluations by success, then speed (a policy that succeeds slowly beats one that drops)
BEST_BY = ("success_rate", "rotation_speed_deg_s")


def make_online_run(cfg, out: Path, learner, *, generation, dataset_id, runner: str = "lockstep"):
    """The :class:`~torchrl_mpc.trainers.OnlineRun` of ``config/train.yaml``: cadence, fingerprint, records."""
    from omegaconf import OmegaConf

    from torchrl_mpc.trainers import OnlineRun

    return OnlineRun(learner, out, evaluate=make_evaluation(cfg), eval_every=cfg.eval.every_steps,
                     checkpoint_every=cfg.checkpoint_every_steps, fingerprint=resume_fingerprint(cfg, runner),
                     resume_from=generation, retired=RETIRED, introduced=INTRODUCED, meta=dict(mpc_dataset=dataset_id),
                     snapshot_steps=list(cfg.snapshot_steps), keep_best=BEST_BY if cfg.eval.keep_best else (),
                     logger=make_logger(cfg, out, "online" if runner == "lockstep" else "online_async"),
                     total_steps=cfg.online.total_steps, desc=f"{runner} {cfg.ablation.name}",
                     summary=dict(ablation=OmegaConf.to_container(cfg.ablation), seed=cfg.seed, obj=cfg.env.obj,
                                  init_checkpoint=cfg.init_checkpoint))
