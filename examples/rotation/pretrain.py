"""Stage 2: behaviour cloning of the actor, then Soft-SARSA of the critic ensemble, on the MPC data.

BC: episodes are drawn with P = softmax(return / T), steps uniformly within; the loss is the MSE
between the actor's pre-tanh mean and arctanh(clip(a_demo, -1+eps, 1-eps)); the std head is held at
the constant 0.3. Soft-SARSA then fits the 10 critics to r + gamma (1 - d) [min of 2 random target
critics at (s', a'_demo) - alpha_eff log pi_BC(a'_demo|s')] with the BC actor frozen. The critics,
targets and temperature live in the online SAC loss, so the online stage starts from them as is.

Writes ``<run_dir>/<pretrain_dir>/learner.pt`` (actor, SAC loss state; ``pretrain_dir`` is ``pretrain``
by default, e.g. ``pretrain_seed1`` for another seed's pretraining on the same MPC data) and the logs.

    python examples/rotation/pretrain.py pretrain.bc_steps=12000 pretrain.sarsa_steps=50000
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from torchrl.data import ReplayBuffer
from tqdm import tqdm

from torchrl_mpc.data import ReturnWeightedEpisodeSampler
from torchrl_mpc.persistence import RunLock, load_learner_file, read_json, save_learner_state
from torchrl_mpc.objectives import BCPretrainLoss, SoftSARSALoss
from utils import fingerprint, load_mpc_buffer, make_learner, make_logger, require, write_json


def pretrain(cfg: DictConfig) -> dict:
    for name in ("bc_steps", "sarsa_steps"):
        require(cfg, f"pretrain.{name}", int, lambda v: v >= 0, "an integer >= 0")
    for name in ("batch_size", "log_every"):
        require(cfg, f"pretrain.{name}", int, lambda v: v >= 1, "an integer >= 1")
    out = Path(cfg.run_dir) / cfg.pretrain_dir
    with RunLock(out):
        return _pretrain(cfg, out)


def _pretrain(cfg: DictConfig, out: Path) -> dict:
    p = cfg.pretrain
    if cfg.resume and (out / "learner.pt").exists() and (out / "summary.json").exists():
        saved = load_learner_file(out / "learner.pt")["config"]
        if saved != fingerprint(cfg):
            raise ValueError(f"{out / 'learner.pt'} was pretrained with {saved}, this run has {fingerprint(cfg)}: "
                             "use another pretrain_dir, or resume=false to pretrain again")
        print(f"{out / 'learner.pt'} exists: pretraining skipped (resume=false pretrains again)")
        return read_json(out / "summary.json", what="pretraining summary")
    mpc_data, dataset_id = load_mpc_buffer(cfg.run_dir)
    torch.manual_seed(cfg.seed)
    actor, sac_loss = make_learner(cfg)
    logger = make_logger(cfg, out, "pretrain")
    start = time.perf_counter()

    # -- behaviour cloning (return-weighted episodes) --------------------------------------------
    sampler = ReturnWeightedEpisodeSampler(episode_key="episode_id", return_key="episode_return",
                                           temperature=p.return_temperature, top_k=p.top_k)
    bc_data = ReplayBuffer(storage=mpc_data.storage, sampler=sampler, batch_size=p.batch_size)
    bc_loss = BCPretrainLoss(actor, action_eps=p.action_eps, std=p.bc_std)
    bc_optim = torch.optim.Adam(bc_loss.parameters(), lr=p.bc_lr)
    for step in tqdm(range(p.bc_steps), desc="BC", unit="step"):
        loss = bc_loss(bc_data.sample())["loss_bc"]
        bc_optim.zero_grad(set_to_none=True)
        loss.backward()
        bc_optim.step()
        if step % p.log_every == 0 or step == p.bc_steps - 1:
            logger.log_scalar("loss_bc", loss.item(), step=step)

    # -- Soft-SARSA on the recorded next actions -------------------------------------------------
    sarsa_data = ReplayBuffer(storage=mpc_data.storage, batch_size=p.batch_size)
    sarsa = SoftSARSALoss(sac_loss, actor_network=actor, alpha_eff=p.alpha_eff, action_eps=p.action_eps)
    critic_optim = torch.optim.Adam(sarsa.parameters(), lr=p.sarsa_lr)
    for step in tqdm(range(p.sarsa_steps), desc="Soft-SARSA", unit="step"):
        td = sarsa(sarsa_data.sample())
        critic_optim.zero_grad(set_to_none=True)
        td["loss_qvalue"].backward()
        critic_optim.step()
        sarsa.update_target_params()
        if step % p.log_every == 0 or step == p.sarsa_steps - 1:
            logger.log_scalar("loss_sarsa", td["loss_qvalue"].item(), step=p.bc_steps + step)
            logger.log_scalar("q_mean", td["state_action_value"].mean().item(), step=p.bc_steps + step)

    save_learner_state(out / "learner.pt", actor=actor, sac_loss=sac_loss,
                       config=fingerprint(cfg), mpc_dataset=dataset_id)
    summary = dict(bc_steps=p.bc_steps, sarsa_steps=p.sarsa_steps, wall_s=time.perf_counter() - start,
                   transitions=len(mpc_data), mpc_dataset=dataset_id)
    write_json(out / "summary.json", summary)
    return summary


@hydra.main(config_path="config", config_name="pretrain", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(pretrain(cfg))


if __name__ == "__main__":
    main()
