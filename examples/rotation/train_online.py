"""Stage 3: online SAC with the 10-critic ensemble, mixed replay and MPC-guided collection.

Reads top to bottom like TorchRL's sota scripts: logger -> envs -> model (optionally pretrained) ->
loss -> MPC and schedule -> collector -> replay -> optimisers -> loop. The ablation switches pick the
uses of MPC: R (30 % of every minibatch from the fixed MPC buffer), P (start from the pretrained
actor and critics), G (MPC chunks during collection, decaying to none after K steps).

Every ``eval.every_steps`` online steps, ``eval.episodes`` policy-only episodes run on a separate
plant instance (they count neither as training steps nor as training drops). Metrics go to a TorchRL
logger and to ``evaluations.csv`` against online_minutes (env steps / 10 Hz) and wall time; every
training drop is a row of ``drops.csv`` (``torchrl_mpc.persistence.DropLog``; ``examples/results/drop_report.py`` summarises),
and every evaluation drop a row of ``eval_drops.csv`` at the online step its evaluation ran at.

Every ``checkpoint_every_steps`` the run commits one checkpoint generation to ``checkpoint/``
(learner, optimisers, schedule, MPC sampler, counters, RNG states and the online replay's filled rows,
with a sha256 manifest; see ``torchrl_mpc.persistence.CheckpointStore``). A checkpoint is a stop point, as on a
rig: the training episode in progress ends there (the next starts fresh from a plant seeded by the
step count), in an uninterrupted run exactly as in one resumed from it, so a resumed run ends with
the same parameters bit for bit. A rerun resumes (``resume=true``); a run directory with outputs but
no loadable checkpoint stops with an error instead of starting over, and ``resume=false`` starts
over after moving the old outputs aside. One process at a time holds a run (``run.lock``).

    python examples/rotation/train_online.py ablation=full seed=0 online.total_steps=27000

``init_checkpoint`` starts from another run's learner instead (actor, critics, targets, temperature;
fresh optimisers), e.g. to adapt a trained policy to a new object (``examples/adaptation``): a
``checkpoint/`` directory or a learner ``.pt`` file.
"""
from __future__ import annotations

import copy
import json
import random
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from tqdm import tqdm

from torchrl_mpc.collectors import CONTROLLER_KEY, ChunkSchedule, ChunkedMixturePolicy, POLICY, mixture_spec
from torchrl_mpc.data import MixedReplayBuffer, OFFLINE, add_next_action
from torchrl_mpc.persistence import (
    CheckpointError,
    CheckpointStore,
    DropLog,
    LEARNER_FILE,
    RunLock,
    apply_learner_state,
    buffer_payload,
    learner_state,
    load_learner_file,
    restore_buffer,
    save_learner_state,
)
from torchrl_mpc.modules import set_constant_std
from torchrl_mpc.objectives import BCPretrainLoss
from torchrl_mpc.runtime import configure_cpu_learner
from utils import (
    MetricsTable,
    evaluate_task,
    make_shield,
    fingerprint,
    linear_warmup,
    load_mpc_buffer,
    make_learner,
    make_logger,
    make_mpc,
    make_train_env,
    mpc_dataset_path,
    prepare_run_dir,
    require,
    select_transitions,
    write_json,
)

ONLINE_EPISODE_OFFSET = 1_000_000  # online episode ids start here (offline ids are 0..N-1)
WARMUP_UNITS = ("actor_updates", "gradient_steps")  # what optim.actor_warmup_updates counts
REPLAY_PREFIX = "replay/online"    # the online buffer's chunk files inside a checkpoint generation


def learner_device(cfg: DictConfig) -> torch.device:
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


def check_config(cfg: DictConfig, run_dir: Path) -> None:
    """Fail before any long work: bad types, bad schedule, bad ratio, bad device, missing inputs."""
    learner_device(cfg)
    ChunkSchedule(p0=cfg.schedule.p0, ramp_steps=cfg.schedule.ramp_steps, chunk_length=cfg.schedule.chunk_length)
    o = cfg.online
    require(cfg, "online.offline_ratio", float, lambda v: 0.0 <= v < 1.0, "a number in [0, 1)")
    for key in ("online.total_steps", "online.frames_per_batch", "online.batch_size", "online.actor_every",
                "online.replay_capacity", "checkpoint_every_steps", "eval.every_steps", "eval.episodes",
                "eval.max_steps", "env.max_steps"):
        require(cfg, key, int, lambda v: v >= 1, "an integer >= 1")
    require(cfg, "online.utd", int, lambda v: v >= 0, "an integer >= 0")
    require(cfg, "online.learning_starts", int, lambda v: v >= 0, "an integer >= 0")
    require(cfg, "online.actor_delay_steps", int, lambda v: v >= 0, "an integer >= 0")
    require(cfg, "seed", int, lambda v: True, "an integer")
    for key in ("optim.actor_lr", "optim.critic_lr", "optim.alpha_lr"):
        require(cfg, key, float, lambda v: v > 0, "a number > 0")
    require(cfg, "optim.actor_warmup_updates", int, lambda v: v >= 0, "an integer >= 0")
    require(cfg, "optim.actor_warmup_unit", str, lambda v: v in WARMUP_UNITS, f"one of {WARMUP_UNITS}")
    if any(k % o.frames_per_batch for k in cfg.snapshot_steps):
        raise ValueError(f"snapshot_steps {list(cfg.snapshot_steps)} must be multiples of online.frames_per_batch "
                         f"({o.frames_per_batch}): snapshots are taken between collection batches")
    if cfg.checkpoint_every_steps % o.frames_per_batch:
        raise ValueError(f"checkpoint_every_steps ({cfg.checkpoint_every_steps}) must be a multiple of "
                         f"online.frames_per_batch ({o.frames_per_batch}): checkpoints are taken between batches")
    if cfg.env.clock not in ("lockstep", "wall"):
        raise ValueError(f"env.clock={cfg.env.clock!r} is not allowed: it must be lockstep or wall")
    require(cfg, "env.time_scale", float, lambda v: v > 0, "a number > 0 (1 = real time)")
    if cfg.env.continuous and cfg.env.task != "rotation":
        raise ValueError(f"env.continuous applies to the rotation task only, env.task is {cfg.env.task!r}")
    a = cfg.ablation
    require(cfg, "online.mpc_anchor_weight", float, lambda v: v >= 0, "a number >= 0 (0: no anchor, the paper)")
    if o.mpc_anchor_steps is not None:
        require(cfg, "online.mpc_anchor_steps", int, lambda v: v >= 1, "an integer >= 1 or null (schedule.ramp_steps)")
    if o.start_std is not None:
        require(cfg, "online.start_std", float, lambda v: 1e-5 <= v <= 5, "a std in [1e-5, 5] or null")
    if o.mpc_anchor_weight > 0 and not a.replay:
        raise ValueError(f"online.mpc_anchor_weight={o.mpc_anchor_weight} clones the MPC rows of the mixed replay, "
                         f"but ablation {a.name!r} has no offline replay (R): set it to 0")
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


# Everything that defines a run: a checkpoint resumes only a run with the same values
# (``online.total_steps`` may grow).
RESUME_KEYS = ("seed", "network", "sac", "optim", "ablation", "online", "schedule", "env", "mpc", "shield", "eval",
               "checkpoint_every_steps")


def resume_fingerprint(cfg: DictConfig) -> dict:
    """What a resumed run must share with its checkpoint, including where its learner started from."""
    return dict(fingerprint(cfg, RESUME_KEYS), start=dict(init_checkpoint=cfg.init_checkpoint,
                                                           pretrain_dir=cfg.pretrain_dir))


def compatible(saved: dict, mine: dict, source) -> None:
    """Refuse a checkpoint (``source``) whose fingerprint ``saved`` differs from this run's ``mine``."""
    for key in mine:
        if saved.get(key) != mine[key]:
            raise ValueError(
                f"checkpoint was written with {key}={saved.get(key)}, this run has {key}={mine[key]} ({source}): "
                "use a fresh run_dir or run_name, or the same settings"
            )


def rng_state() -> dict:
    return dict(torch=torch.get_rng_state(), numpy=json.dumps(np.random.get_state()[1].tolist()),
                numpy_pos=int(np.random.get_state()[2]), python=json.dumps(random.getstate()[1]))


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", np.array(json.loads(state["numpy"]), dtype=np.uint32), state["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(json.loads(state["python"])), None))


def record_batch(batch, counters: dict, traj_offset: int = 0):
    """Label a collected batch for the replay and count its steps, drops and misses per controller.

    Returns the transitions to store. ``traj_offset`` shifts the collector's trajectory ids (a new
    collector numbers them from 0 again). Shared by the lockstep and the asynchronous runner.
    """
    steps = batch.numel()
    if CONTROLLER_KEY not in batch.keys():  # no guidance: the policy ran every step
        batch.set(CONTROLLER_KEY, torch.full(batch.shape, POLICY, dtype=torch.int64))
    traj = batch["collector", "traj_ids"] + traj_offset
    counters["episodes"] = max(counters["episodes"], int(traj.max()) + 1)
    batch.set("episode_id", traj + ONLINE_EPISODE_OFFSET)
    batch.set("episode_return", batch["next", "episode_reward"].reshape(batch.shape))
    add_next_action(batch)
    counters["online_steps"] += steps
    by_mpc = batch[CONTROLLER_KEY] != POLICY
    dropped = batch["next", "dropped"].reshape(batch.shape)
    counters["drops"] += int(dropped.sum())
    counters["mpc_drops"] += int((dropped & by_mpc).sum())  # in MPC chunks
    counters["mpc_steps"] += int(by_mpc.sum())
    if "shield_intervened" in batch.keys():  # MPC chunks the safety shield started (counted in mpc_steps too)
        counters["shield_interventions"] = counters.get("shield_interventions", 0) + int(batch["shield_intervened"].sum())
    missed = batch["next", "deadline_missed"].reshape(batch.shape)
    counters["misses_policy"] += int((missed & ~by_mpc).sum())
    counters["misses_mpc"] += int((missed & by_mpc).sum())
    return select_transitions(batch).reshape(-1)


def start_learner(cfg: DictConfig, run_dir: Path, actor, sac_loss) -> None:
    """Load the run's starting learner into ``actor``/``sac_loss``: the pretrained one for P, or
    ``init_checkpoint`` (another run's, e.g. to adapt to a new object); from scratch otherwise."""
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
    compatible(saved, fingerprint(cfg), start_from)
    target_entropy = sac_loss.target_entropy.clone()  # this run's (the loaded state holds the starting learner's)
    apply_learner_state(state, source=str(start_from), actor=actor, sac_loss=sac_loss)
    sac_loss.target_entropy.copy_(target_entropy)
    if cfg.online.get("start_std") is not None:
        # The exploration noise the online stage starts with (the pretrained learner's constant std otherwise).
        set_constant_std(actor, float(cfg.online.start_std))


def make_optimizers(cfg: DictConfig, sac_loss) -> tuple[dict, torch.optim.lr_scheduler.LRScheduler]:
    """Adam for the actor, the critics and alpha, and the actor's linear learning-rate warm-up."""
    optimizers = dict(
        actor=torch.optim.Adam(list(sac_loss.actor_network_params.values(True, True)), lr=cfg.optim.actor_lr),
        critic=torch.optim.Adam(list(sac_loss.qvalue_network_params.values(True, True)), lr=cfg.optim.critic_lr),
        alpha=torch.optim.Adam([sac_loss.log_alpha], lr=cfg.optim.alpha_lr),
    )
    return optimizers, linear_warmup(optimizers["actor"], cfg.optim.actor_warmup_updates)


def make_replay(cfg: DictConfig, offline) -> MixedReplayBuffer:
    """The online replay, mixed with the fixed MPC buffer ``offline`` when R is on."""
    a, o = cfg.ablation, cfg.online
    return MixedReplayBuffer(offline if a.replay else None, offline_ratio=o.offline_ratio if a.replay else 0.0,
                             batch_size=o.batch_size, online_capacity=o.replay_capacity,
                             min_online=None if a.replay else o.learning_starts)


def restore_run(generation, cfg: DictConfig, run_dir: Path, *, run_fingerprint: dict, dataset_id, components: dict,
                counters: dict, replay: MixedReplayBuffer) -> None:
    """Resume from a verified checkpoint generation: learner, optimisers, counters, RNG and online replay.

    Refuses a checkpoint of other settings, one trained on another MPC dataset, and one whose replay
    length disagrees with its counters.
    """
    source = generation.path
    state = generation.load(LEARNER_FILE)
    compatible(state.get("config", {}), run_fingerprint, source)
    if generation.meta.get("mpc_dataset") != dataset_id:
        raise CheckpointError(f"{source} was trained with MPC dataset {generation.meta.get('mpc_dataset')}, "
                              f"{mpc_dataset_path(run_dir) if dataset_id else 'none'} is now {dataset_id}: the "
                              "dataset changed under the run; restore it or start a fresh run")
    rest = apply_learner_state(state, source=str(source), **components)
    counters.update(rest["counters"])
    set_rng_state(rest["rng"])
    restore_buffer(replay.online_buffer, generation, REPLAY_PREFIX, generation.meta["replay"])
    if len(replay.online_buffer) != min(counters["online_steps"], cfg.online.replay_capacity):
        raise CheckpointError(f"{source}: the online replay holds {len(replay.online_buffer)} rows but the counters "
                              f"say {counters['online_steps']} online steps; the checkpoint is inconsistent")
    print(f"resumed from {source} at {counters['online_steps']} online steps, {counters['updates']} updates")


def interval_mpc_share(counters: dict) -> float:
    """The measured share of MPC steps since the previous call (the last evaluation row); 0 before any step."""
    steps = counters["online_steps"] - counters.get("row_online_steps", 0)
    share = (counters["mpc_steps"] - counters.get("row_mpc_steps", 0)) / steps if steps > 0 else 0.0
    counters["row_online_steps"], counters["row_mpc_steps"] = counters["online_steps"], counters["mpc_steps"]
    return share


class MPCAnchor:
    """Behaviour cloning on the MPC rows of each minibatch, added to the actor's SAC loss while the critic
    learns the online data. Not in the paper: a test of whether the early collapse is the actor climbing the
    pretrained critic's extrapolation. At weights 0.4 and 2 it did not stop it (docs/experiments/collapse).

    The term is :class:`~torchrl_mpc.objectives.BCPretrainLoss` (pre-tanh, mean only) on the rows tagged
    offline by the mixed replay, scaled as in TD3+BC by the batch's mean ``|Q|`` so that ``weight`` has no
    unit, and annealed linearly from ``weight`` to 0 over ``steps`` online steps.
    """

    def __init__(self, actor, *, weight: float, steps: int, source_key="source"):
        if not weight > 0 or not steps > 0:
            raise ValueError(f"the MPC anchor needs a weight > 0 and steps > 0, got {weight} and {steps}")
        self.bc = BCPretrainLoss(actor, std=None)  # std=None: the std head is SAC's, BC moves the mean only
        self.base_weight, self.steps, self.source_key = float(weight), int(steps), source_key

    def weight(self, online_steps: int) -> float:
        return self.base_weight * max(0.0, 1.0 - online_steps / self.steps)

    def loss(self, batch, q_scale: torch.Tensor, online_steps: int) -> torch.Tensor | None:
        """``weight * |Q| * L_BC(offline rows)``, or ``None`` once annealed away or with no offline row."""
        weight = self.weight(online_steps)
        offline = batch[batch.get(self.source_key) == OFFLINE]
        if weight == 0.0 or offline.shape[0] == 0:  # (TensorDict.numel() is 1 for an empty batch)
            return None
        return weight * q_scale.detach() * self.bc.bc_loss(offline)[0]


def make_anchor(cfg: DictConfig, actor) -> MPCAnchor | None:
    """The MPC anchor of ``online.mpc_anchor_weight`` (``None`` at 0, the paper), annealed over
    ``online.mpc_anchor_steps`` (the guidance ramp's ``schedule.ramp_steps`` when null)."""
    weight = cfg.online.get("mpc_anchor_weight") or 0.0
    if weight == 0.0:
        return None
    steps = cfg.online.get("mpc_anchor_steps") or cfg.schedule.ramp_steps
    return MPCAnchor(actor, weight=weight, steps=steps)


def sac_update(batch, sac_loss, optimizers: dict, actor_warmup, counters: dict, online: DictConfig,
               warmup_unit: str = "actor_updates", anchor: MPCAnchor | None = None) -> dict:
    """One critic update; every ``online.actor_every``-th also updates the actor and alpha (REDQ's
    schedule), once ``online.actor_delay_steps`` online steps are collected. The actor's warm-up advances
    per actor update or, with ``warmup_unit="gradient_steps"``, per critic update. With ``anchor``, the
    actor's loss also clones the MPC rows (:class:`MPCAnchor`). Returns the losses."""
    loss_q, meta_q = sac_loss.qvalue_loss(batch)
    optimizers["critic"].zero_grad(set_to_none=True)
    loss_q.backward()
    optimizers["critic"].step()
    sac_loss.update_target_params()
    counters["updates"] += 1
    if warmup_unit == "gradient_steps":
        actor_warmup.step()
    out = dict(loss_qvalue=loss_q.item())
    if counters["updates"] % online.actor_every == 0 and counters["online_steps"] >= online.actor_delay_steps:
        loss_pi, meta = sac_loss.actor_loss(batch)
        loss_alpha, _ = sac_loss.alpha_loss(meta["log_prob"])
        loss_anchor = None if anchor is None else anchor.loss(
            batch, meta_q["state_action_value"].abs().mean(), counters["online_steps"])
        for key in ("actor", "alpha"):
            optimizers[key].zero_grad(set_to_none=True)
        (loss_pi + loss_alpha + (0.0 if loss_anchor is None else loss_anchor)).backward()
        if loss_anchor is not None:
            out.update(loss_anchor=loss_anchor.item())
        optimizers["actor"].step()
        optimizers["alpha"].step()
        if warmup_unit == "actor_updates":
            actor_warmup.step()
        counters["actor_updates"] += 1
        out.update(loss_actor=loss_pi.item(), loss_alpha=loss_alpha.item(), alpha=sac_loss.alpha.item())
    return out


def train(cfg: DictConfig) -> dict:
    run_dir = Path(cfg.run_dir)
    check_config(cfg, run_dir)
    out = run_dir / "online" / cfg.run_name
    with RunLock(out):
        return _train(cfg, run_dir, out)


def _train(cfg: DictConfig, run_dir: Path, out: Path) -> dict:
    a, o = cfg.ablation, cfg.online
    configure_cpu_learner()  # flush denormals, keep malloc from returning buffers (benchmarks/learner.py)
    store = CheckpointStore(out / "checkpoint")
    resuming = prepare_run_dir(out, store, resume=bool(cfg.resume), outputs=("evaluations.csv", "summary.json"))
    generation = store.load() if resuming else None  # verified; falls back to the previous one, saying so
    logger = make_logger(cfg, out, "online")

    # -- model -----------------------------------------------------------------------------------
    device = learner_device(cfg)
    actor, sac_loss = make_learner(cfg)
    if not resuming:
        start_learner(cfg, run_dir, actor, sac_loss)
    actor, sac_loss = actor.to(device), sac_loss.to(device)
    # The plant acts with a CPU copy of the actor (refreshed after each batch of updates); on a CPU
    # learner it is the learner's actor itself.
    plant_actor = actor if device.type == "cpu" else copy.deepcopy(actor).cpu()
    optimizers, actor_warmup = make_optimizers(cfg, sac_loss)
    anchor = make_anchor(cfg, actor)

    # -- collection: the plant, the MPC and the schedule ------------------------------------------
    env = make_train_env(cfg, continuous=cfg.env.continuous, on_clock=True)
    eval_env = make_train_env(cfg, seed_offset=10_000)  # its own plant: eval never touches training counters
    if a.guidance:
        mpc = make_mpc(cfg)
        s = cfg.schedule
        schedule = ChunkSchedule(p0=s.p0, ramp_steps=s.ramp_steps, chunk_length=s.chunk_length)
        spec = mixture_spec(plant_actor, mpc, env)
        acting = plant_actor
        if cfg.shield.enabled:  # the policy's steps pass the safety shield, which hands some to the MPC
            acting = make_shield(cfg, plant_actor, mpc)
            spec.update(acting.spec)
        policy = ChunkedMixturePolicy(acting, mpc, schedule, spec=spec, seed=cfg.seed)
    elif cfg.shield.enabled:  # no guidance, but the policy's steps still pass the shield
        policy = make_shield(cfg, plant_actor)
    else:
        policy = plant_actor

    # -- replay ----------------------------------------------------------------------------------
    offline, dataset_id = load_mpc_buffer(run_dir) if (a.replay or a.pretrain) else (None, None)
    replay = make_replay(cfg, offline)

    # Everything with a state_dict that a checkpoint saves and a resume restores.
    components = dict(actor=actor, sac_loss=sac_loss, actor_warmup=actor_warmup,
                      **{f"optim_{k}": v for k, v in optimizers.items()},
                      **({"schedule": policy} if a.guidance else {}))
    counters = dict(online_steps=0, updates=0, actor_updates=0, drops=0, mpc_drops=0, episodes=0, mpc_steps=0, wall_s=0.0,
                    misses_policy=0, misses_mpc=0,  # steps whose command missed its tick (wall-clock plant)
                    next_eval=0, eval_rows=0,
                    next_checkpoint=cfg.checkpoint_every_steps)
    if resuming:
        restore_run(generation, cfg, run_dir, run_fingerprint=resume_fingerprint(cfg), dataset_id=dataset_id,
                    components=components, counters=counters, replay=replay)
    table = MetricsTable(out / "evaluations.csv", resume=resuming, keep_rows=counters["eval_rows"])
    drop_log = DropLog(out / "drops.csv", resume=resuming, keep_until=counters["online_steps"])
    # The periodic evaluations' drops, each at the online step its evaluation ran at; a resume reruns the
    # evaluations from next_eval on, so their rows go.
    eval_drop_log = DropLog(out / "eval_drops.csv", resume=resuming, keep_until=counters["next_eval"] - 1)

    def checkpoint() -> None:
        files, replay_meta = buffer_payload(replay.online_buffer, REPLAY_PREFIX)
        files[LEARNER_FILE] = learner_state(**components, counters=dict(counters), rng=rng_state(),
                                            config=resume_fingerprint(cfg))
        store.save(files, meta=dict(counters=dict(counters), replay=replay_meta, mpc_dataset=dataset_id))

    def snapshot() -> None:
        # The learner as it was at a chosen online step (e.g. 20 minutes, for the extended evaluation).
        step = counters["online_steps"]
        save_learner_state(out / f"snapshot_step{step}.pt", actor=actor, sac_loss=sac_loss,
                           config=fingerprint(cfg), counters=dict(counters))

    def evaluate() -> None:
        eval_env.set_seed(cfg.seed + 10_000 + counters["online_steps"])  # the same episodes after a resume
        metrics = evaluate_task(cfg, eval_env, plant_actor, episodes=cfg.eval.episodes, max_steps=cfg.eval.max_steps,
                                drop_log=eval_drop_log, online_step=counters["online_steps"])
        metrics.pop("speeds_deg_s", None)  # per-episode list: the table keeps scalars
        row = dict(online_steps=counters["online_steps"], online_minutes=counters["online_steps"] / 600.0,
                   wall_s=counters["wall_s"], updates=counters["updates"], drops=counters["drops"],
                   mpc_drops=counters["mpc_drops"],
                   mpc_fraction=interval_mpc_share(counters),  # measured: MPC steps since the last row
                   mpc_prob=policy.mpc_fraction if a.guidance else 0.0,  # scheduled: the chance a new chunk is the MPC's
                   mpc_steps=counters["mpc_steps"], misses_policy=counters["misses_policy"],
                   misses_mpc=counters["misses_mpc"], shield_interventions=counters.get("shield_interventions", 0),
                   **metrics, **last_losses)
        table.append(row)
        counters["eval_rows"] += 1
        for key, value in row.items():
            logger.log_scalar(key, float(value), step=counters["online_steps"])
        bar.set_postfix(success=row["success_rate"], drops=row["drops"])

    def collect_segment(frames: int) -> None:
        """Collect (and learn) ``frames`` steps from a fresh episode: one checkpoint interval."""
        env.set_seed(cfg.seed + counters["online_steps"])  # the step count seeds the plant: resume-exact
        collector = Collector(env, policy, frames_per_batch=o.frames_per_batch, total_frames=frames)
        traj_offset = counters["episodes"]  # a new collector numbers trajectories from 0 again
        for batch in collector:
            steps = batch.numel()
            prev = counters["online_steps"]
            replay.extend(record_batch(batch, counters, traj_offset))
            drop_log.add(batch, first_online_step=prev)
            bar.update(steps)

            if replay.can_sample():
                for _ in range(o.utd * steps):
                    last_losses.update(sac_update(replay.sample().to(device), sac_loss, optimizers, actor_warmup, counters, o,
                                                  cfg.optim.actor_warmup_unit, anchor))
                if plant_actor is not actor:
                    plant_actor.load_state_dict(actor.state_dict())
            counters["wall_s"] = time.perf_counter() - start
            if counters["online_steps"] >= counters["next_eval"]:
                evaluate()
                counters["next_eval"] += cfg.eval.every_steps
            if any(prev < k <= counters["online_steps"] for k in cfg.snapshot_steps):
                snapshot()
        collector.shutdown()

    last_losses = dict(loss_actor=float("nan"), loss_qvalue=float("nan"), loss_alpha=float("nan"), alpha=float("nan"))
    if anchor is not None:
        last_losses.update(loss_anchor=float("nan"))
    bar = tqdm(total=o.total_steps, initial=counters["online_steps"], desc=f"online {a.name}", unit="step",
               mininterval=2.0)
    start = time.perf_counter() - counters["wall_s"]
    if not resuming:
        checkpoint()  # before any output: a run with outputs always has a checkpoint to resume from
    if counters["online_steps"] == 0 and counters["next_eval"] == 0:
        evaluate()  # the starting point of every curve
        counters["next_eval"] = cfg.eval.every_steps
    while counters["online_steps"] < o.total_steps:
        until = min(counters["next_checkpoint"], o.total_steps)
        collect_segment(-(-(until - counters["online_steps"]) // o.frames_per_batch) * o.frames_per_batch)
        while counters["next_checkpoint"] <= counters["online_steps"]:
            counters["next_checkpoint"] += cfg.checkpoint_every_steps
        checkpoint()
    bar.close()
    summary = dict(ablation=OmegaConf.to_container(a), seed=cfg.seed, obj=cfg.env.obj, init_checkpoint=cfg.init_checkpoint,
                   **counters,
                   online_minutes=counters["online_steps"] / 600.0)
    write_json(out / "summary.json", summary)
    return summary


@hydra.main(config_path="config", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(train(cfg))


if __name__ == "__main__":
    main()
