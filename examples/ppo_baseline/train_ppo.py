"""Sim-to-real PPO baseline: train in the randomised simulator only, then evaluate in it and on the plant.

The simulator is the digital twin's physics (5 ms step, nominal damping, no latency) with the paper's
domain randomisation (``sim-dr``: object size, mass, friction, initial pose and hand gains, drawn per
episode) and Gaussian noise on every observation entry and on the action. Actions pass through an
exponential moving average (alpha 0.5) that stays part of the controller on the plant. Observation
(60), action (16 joint targets) and control rate (10 Hz) are those of the SAC policy.

TorchRL parts: ``Collector`` over a ``SerialEnv`` of ``ppo.num_envs`` tasks, ``GAE`` and ``ClipPPOLoss``.
The settings follow the paper's SB3 table (``config/ppo.yaml``); deviations forced by this machine
are the number of envs and the total budget (stated in the config and in ``summary.json``).
Checkpoints every ``checkpoint_every_updates`` updates; a rerun resumes. Finally it runs the
extended evaluation (until 20 successes, at most 40 trials) in simulation and on the plant and
writes ``<run_dir>/final.json`` and the training curve ``<run_dir>/training.csv``.

    python examples/ppo_baseline/train_ppo.py ppo.total_frames=1000000
"""
from __future__ import annotations

import functools
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm import tqdm

from torchrl_mpc.evaluation import evaluate_rotation
from torchrl_mpc.persistence import MetricsTable, RunLock, load_learner_state, save_learner_state, write_json
from torchrl_mpc.envs import ActionEMA, ActionNoise, ObservationNoise, make_env


OBS_DIM, ACTION_DIM = 60, 16


def make_sim_env(cfg, num_envs: int, seed: int):
    """The randomised simulator the policy trains in (never the plant)."""
    e = cfg.env
    wrappers = [functools.partial(ObservationNoise, sigmas=dict(e.obs_noise)),
                functools.partial(ActionNoise, sigma=e.action_noise),
                functools.partial(ActionEMA, alpha=e.action_ema)]
    return make_env(e.task, obj=e.obj, gap=e.sim_gap, physics_timestep=e.sim_physics_timestep, seed=seed,
                    num_envs=num_envs, max_episode_steps=e.max_steps, wrappers=wrappers)


def make_plant_env(cfg, seed: int):
    """The plant, behind the same controller interface (action EMA; no added noise: the plant has its own)."""
    e = cfg.env
    return make_env(e.task, obj=e.obj, gap=e.plant_gap, seed=seed, max_episode_steps=e.max_steps,
                    wrappers=[functools.partial(ActionEMA, alpha=e.action_ema)])


def make_ppo_modules(cfg, action_spec):
    """Tanh-Gaussian actor with a state-independent log-std, and a value net (separate 64x64 tanh MLPs)."""
    n = cfg.network
    torch.manual_seed(cfg.seed)
    policy_net = nn.Sequential(
        MLP(in_features=OBS_DIM, out_features=ACTION_DIM, num_cells=list(n.num_cells), activation_class=nn.Tanh),
        AddStateIndependentNormalScale(ACTION_DIM, init_value=n.log_std_init),
    )
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], spec=action_spec, distribution_class=TanhNormal,
        distribution_kwargs=dict(low=-1.0, high=1.0), return_log_prob=True,
    )
    value = ValueOperator(
        MLP(in_features=OBS_DIM, out_features=1, num_cells=list(n.num_cells), activation_class=nn.Tanh),
        in_keys=["observation"],
    )
    return actor, value


def check_config(cfg) -> None:
    p = cfg.ppo
    for key in ("num_envs", "rollout_steps", "total_frames", "epochs", "num_minibatches"):
        if p[key] < 1:
            raise ValueError(f"ppo.{key} must be >= 1, got {p[key]}")
    if p.num_minibatches > p.num_envs * p.rollout_steps:
        raise ValueError(f"ppo.num_minibatches ({p.num_minibatches}) exceeds the rollout size "
                         f"({p.num_envs} envs x {p.rollout_steps} steps)")
    ev = cfg.evaluate
    if not 1 <= ev.until_successes <= ev.max_trials:
        raise ValueError(f"need 1 <= evaluate.until_successes <= evaluate.max_trials, got {ev.until_successes}, {ev.max_trials}")


def train(cfg: DictConfig) -> dict:
    check_config(cfg)
    with RunLock(cfg.run_dir):  # one process per run directory
        return _train(cfg)


def _train(cfg: DictConfig) -> dict:
    p = cfg.ppo
    out = Path(cfg.run_dir)
    ckpt_path = out / "checkpoint.pt"
    resuming = bool(cfg.resume) and ckpt_path.exists()
    env = make_sim_env(cfg, p.num_envs, cfg.seed)
    actor, value = make_ppo_modules(cfg, env.action_spec)
    gae = GAE(gamma=p.gamma, lmbda=p.gae_lambda, value_network=value, average_gae=False)
    loss = ClipPPOLoss(actor, value, clip_epsilon=p.clip_epsilon, entropy_coeff=p.entropy_coeff,
                       critic_coeff=p.critic_coeff, loss_critic_type="l2", normalize_advantage=True)
    optim = torch.optim.Adam(loss.parameters(), lr=p.lr)
    counters = dict(frames=0, updates=0, episodes=0, successes=0, drops=0, wall_s=0.0)
    if resuming:
        rest = load_learner_state(ckpt_path, actor=actor, value=value, optim=optim)
        if rest["config"] != OmegaConf.to_container(cfg.network):
            raise ValueError(f"{ckpt_path} was written with network={rest['config']}, this run has "
                             f"network={OmegaConf.to_container(cfg.network)}: use a fresh run_dir or the same settings")
        counters.update(rest["counters"])
        if "torch_rng" in rest:  # checkpoints before this field resume with a fresh stream
            torch.set_rng_state(rest["torch_rng"])
        print(f"resumed at {counters['frames']} frames")
    table = MetricsTable(out / "training.csv", resume=resuming, keep_until=("frames", counters["frames"]))
    frames_per_batch = p.num_envs * p.rollout_steps
    remaining = p.total_frames - counters["frames"]

    def checkpoint() -> None:
        save_learner_state(ckpt_path, actor=actor, value=value, optim=optim, counters=dict(counters),
                           config=OmegaConf.to_container(cfg.network), torch_rng=torch.get_rng_state())

    if remaining > 0:
        env.set_seed(cfg.seed + counters["frames"])
        collector = Collector(env, actor, frames_per_batch=frames_per_batch,
                              total_frames=-(-remaining // frames_per_batch) * frames_per_batch)
        bar = tqdm(total=p.total_frames, initial=counters["frames"], desc="PPO (sim)", unit="frame", mininterval=5)
        start = time.perf_counter() - counters["wall_s"]
        for batch in collector:
            with torch.no_grad():
                gae(batch)
            flat = batch.reshape(-1)
            for _ in range(p.epochs):
                for idx in torch.randperm(flat.numel()).chunk(p.num_minibatches):
                    parts = loss(flat[idx])
                    total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
                    optim.zero_grad(set_to_none=True)
                    total.backward()
                    torch.nn.utils.clip_grad_norm_(loss.parameters(), p.max_grad_norm)
                    optim.step()
            done = batch["next", "done"].squeeze(-1)
            ended = int(done.sum())
            counters["frames"] += flat.numel()
            counters["updates"] += 1
            counters["episodes"] += ended
            counters["successes"] += int(batch["next", "success"][done].sum())
            counters["drops"] += int(batch["next", "dropped"][done].sum())
            counters["wall_s"] = time.perf_counter() - start
            table.append(dict(
                frames=counters["frames"], updates=counters["updates"], wall_s=counters["wall_s"],
                mean_step_reward=float(batch["next", "reward"].mean()), episodes_ended=ended,
                success_rate=float(batch["next", "success"][done].float().mean()) if ended else float("nan"),
                drop_rate=float(batch["next", "dropped"][done].float().mean()) if ended else float("nan"),
                loss_objective=parts["loss_objective"].item(), loss_critic=parts["loss_critic"].item(),
                entropy=parts["entropy"].item(), action_scale=batch["scale"].mean().item(),
            ))
            bar.update(flat.numel())
            if counters["updates"] % cfg.checkpoint_every_updates == 0:
                checkpoint()
        collector.shutdown()
        bar.close()
        checkpoint()

    # -- extended evaluation: in the simulator it was trained in, and on the plant ---------------------
    ev = cfg.evaluate
    kwargs = dict(episodes=ev.max_trials, max_steps=cfg.env.max_steps, until_successes=ev.until_successes)
    result = dict(
        sim=evaluate_rotation(make_sim_env(cfg, 1, cfg.seed + ev.seed_offset), actor, **kwargs),
        plant=evaluate_rotation(make_plant_env(cfg, cfg.seed + ev.seed_offset), actor, **kwargs),
        training=dict(counters), settings=OmegaConf.to_container(cfg.ppo),
    )
    write_json(out / "final.json", result)
    return result


@hydra.main(config_path="config", config_name="ppo", version_base="1.3")
def main(cfg: DictConfig) -> None:
    result = train(cfg)
    for where in ("sim", "plant"):
        r = result[where]
        print(f"{where}: {r['successes']}/{r['trials']} successes, {r['rotation_speed_deg_s']:.1f} deg/s, "
              f"{r['eval_drops']} drops")


if __name__ == "__main__":
    main()
