"""Stage 2: behaviour cloning of the actor, then Soft-SARSA of the critic ensemble, on the MPC data.

BC: episodes are drawn with P = softmax(return / T), steps uniformly within; the loss is the MSE
between the actor's pre-tanh mean and arctanh(clip(a_demo, -1+eps, 1-eps)); the std head is held at
the constant 0.3. Soft-SARSA then fits the 10 critics to r + gamma (1 - d) [min of 2 random target
critics at (s', a'_demo) - alpha_eff log pi_BC(a'_demo|s')] with the BC actor frozen. The critics,
targets and temperature live in the online SAC loss, so the online stage starts from them as is.

Writes ``<run_dir>/<pretrain_dir>/learner.pt`` (actor, SAC loss state; ``pretrain_dir`` is ``pretrain``
by default, e.g. ``pretrain_seed1`` for another seed's pretraining on the same MPC data) and the logs.

Resumable: every ``pretrain.checkpoint_every`` steps (BC and Soft-SARSA counted together) the actor, the SAC
loss, both optimisers, the random states and the step are committed as a checkpoint generation in
``<pretrain_dir>/checkpoint`` (crash-safe, as the online stage's); rerunning the same command after a stop goes
on from there and gives the same ``learner.pt`` as an uninterrupted run (the CSV logs may repeat the rows after
the last checkpoint). The generations are removed once ``learner.pt`` is written.

``pretrain.init_from`` starts from a saved learner instead of fresh networks (its networks must be this config's):
for example the shipped paper-scale learner refined on this run's own MPC data, with ``pretrain.bc_steps=0``.

    python examples/rotation/pretrain.py pretrain.bc_steps=12000 pretrain.sarsa_steps=50000
    python examples/rotation/pretrain.py pretrain.init_from=$PWD/examples/rotation/pretrained/hex45_seed0.pt \
        pretrain.bc_steps=0 pretrain.sarsa_steps=1000 pretrain.sarsa_lr=1e-4
"""
from __future__ import annotations

import hashlib
import shutil
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.data import ReplayBuffer
from tqdm import tqdm

from torchrl_mpc.data import ReturnWeightedEpisodeSampler
from torchrl_mpc.objectives import BCPretrainLoss, SoftSARSALoss
from torchrl_mpc.persistence import (
    CheckpointStore,
    RunLock,
    apply_learner_state,
    learner_state,
    load_learner_file,
    read_json,
    save_learner_state,
)
from torchrl_mpc.trainers import check_fingerprint, rng_state, set_rng_state
from utils import fingerprint, load_mpc_buffer, make_learner, make_logger, require, write_json

STATE_FILE = "pretrain.pt"
#: Settings that do not change what is learned: a resumed pretraining may change them.
FREE = ("log_every", "checkpoint_every")


def pretrain(cfg: DictConfig) -> dict:
    for name in ("bc_steps", "sarsa_steps"):
        require(cfg, f"pretrain.{name}", int, lambda v: v >= 0, "an integer >= 0")
    for name in ("batch_size", "log_every", "checkpoint_every"):
        require(cfg, f"pretrain.{name}", int, lambda v: v >= 1, "an integer >= 1")
    init_from = cfg.pretrain.init_from
    if init_from is not None and not Path(init_from).is_file():
        raise FileNotFoundError(f"pretrain.init_from={init_from!r} is not a file: give a learner file (a pretrain "
                                "stage's learner.pt, or examples/rotation/pretrained/<name>.pt), or null for fresh networks")
    out = Path(cfg.run_dir) / cfg.pretrain_dir
    with RunLock(out):
        return _pretrain(cfg, out)


def _settings(cfg: DictConfig, dataset_id: str) -> dict:
    """What decides the pretrained learner, flat (``pretrain.sarsa_lr``, ``network.num_cells``, ...), so that a
    mismatch names the setting."""
    pretrain = {k: v for k, v in OmegaConf.to_container(cfg.pretrain).items() if k not in FREE}
    if pretrain.get("init_from") is None:  # fresh networks: recorded as before the key existed, so older runs resume
        pretrain.pop("init_from", None)
    else:  # the file's content decides the result, not its name
        pretrain["init_from_sha256"] = hashlib.sha256(Path(pretrain["init_from"]).read_bytes()).hexdigest()
    nested = dict(fingerprint(cfg), pretrain=pretrain, seed=cfg.seed, mpc_dataset=dataset_id)
    flat = {}
    for group, value in nested.items():
        items = value.items() if isinstance(value, dict) else [(None, value)]
        flat.update({group if name is None else f"{group}.{name}": v for name, v in items})
    return flat


def _check_settings(saved: dict, mine: dict, source: Path) -> None:
    check_fingerprint(saved, mine, source, remedy="rerun with its settings, or resume=false to pretrain again from "
                                                  "step 0, or use another pretrain_dir")


def _pretrain(cfg: DictConfig, out: Path) -> dict:
    p = cfg.pretrain
    store = CheckpointStore(out / "checkpoint")
    if cfg.resume and (out / "learner.pt").exists() and (out / "summary.json").exists():
        saved = load_learner_file(out / "learner.pt")
        if "settings" in saved:  # written by this script
            _check_settings(saved["settings"], _settings(cfg, load_mpc_buffer(cfg.run_dir)[1]), out / "learner.pt")
        elif saved["config"] != fingerprint(cfg):  # a shipped learner (run_all.py's start_from): its networks
            raise ValueError(f"{out / 'learner.pt'} was pretrained with {saved['config']}, this run has "
                             f"{fingerprint(cfg)}: use another pretrain_dir, or resume=false to pretrain again")
        if store.root.exists():
            shutil.rmtree(store.root)  # a stop between learner.pt and this removal left them: nothing to resume
        print(f"{out / 'learner.pt'} exists: pretraining skipped (resume=false pretrains again)")
        return read_json(out / "summary.json", what="pretraining summary")
    mpc_data, dataset_id = load_mpc_buffer(cfg.run_dir)
    torch.manual_seed(cfg.seed)
    actor, sac_loss = make_learner(cfg)
    if p.init_from is not None:
        start = load_learner_file(p.init_from)
        if start.get("config") != fingerprint(cfg):
            raise ValueError(f"pretrain.init_from={p.init_from} holds networks of {start.get('config')}, this run's "
                             f"are {fingerprint(cfg)}: start from a learner of the same networks, or from null")
        apply_learner_state(start, source=str(p.init_from), actor=actor, sac_loss=sac_loss)
        print(f"pretraining starts from {p.init_from}")
    logger = make_logger(cfg, out, "pretrain")

    bc_data = ReplayBuffer(storage=mpc_data.storage, batch_size=p.batch_size, sampler=ReturnWeightedEpisodeSampler(
        episode_key="episode_id", return_key="episode_return", temperature=p.return_temperature, top_k=p.top_k))
    bc_loss = BCPretrainLoss(actor, action_eps=p.action_eps, std=p.bc_std)
    bc_optim = torch.optim.Adam(bc_loss.parameters(), lr=p.bc_lr)
    sarsa_data = ReplayBuffer(storage=mpc_data.storage, batch_size=p.batch_size)
    sarsa = SoftSARSALoss(sac_loss, actor_network=actor, alpha_eff=p.alpha_eff, action_eps=p.action_eps)
    critic_optim = torch.optim.Adam(sarsa.parameters(), lr=p.sarsa_lr)

    # -- where a stopped pretraining left off --------------------------------------------------------
    settings = _settings(cfg, dataset_id)
    components = dict(actor=actor, sac_loss=sac_loss, optim_bc=bc_optim, optim_critic=critic_optim)
    first, wall_before = 0, 0.0
    if not cfg.resume and store.exists():
        shutil.rmtree(store.root)  # resume=false asks for a fresh pretraining: an old step must not be picked up
    if store.exists():
        generation = store.load()
        state = generation.load(STATE_FILE)
        _check_settings(state["settings"], settings, generation.path)
        rest = apply_learner_state(state, source=str(generation.path), **components)
        set_rng_state(rest["rng"])
        first, wall_before = rest["step"], rest["wall_s"]
        print(f"pretraining resumed at step {first} of {p.bc_steps + p.sarsa_steps} from {generation.path}")
    start = time.perf_counter()

    def checkpoint(done: int) -> None:
        store.save({STATE_FILE: learner_state(**components, step=done, rng=rng_state(), settings=settings,
                                              wall_s=wall_before + time.perf_counter() - start)},
                   meta=dict(step=done))

    # -- behaviour cloning (return-weighted episodes), then Soft-SARSA on the recorded next actions ---------
    total = p.bc_steps + p.sarsa_steps
    bc_bar = tqdm(total=p.bc_steps, initial=min(first, p.bc_steps), desc="BC", unit="step")
    sarsa_bar = None
    for step in range(first, total):
        if step < p.bc_steps:
            loss = bc_loss(bc_data.sample())["loss_bc"]
            bc_optim.zero_grad(set_to_none=True)
            loss.backward()
            bc_optim.step()
            bc_bar.update()
            if step % p.log_every == 0 or step == p.bc_steps - 1:
                logger.log_scalar("loss_bc", loss.item(), step=step)
        else:
            if sarsa_bar is None:
                bc_bar.close()
                sarsa_bar = tqdm(total=p.sarsa_steps, initial=step - p.bc_steps, desc="Soft-SARSA", unit="step")
            td = sarsa(sarsa_data.sample())
            critic_optim.zero_grad(set_to_none=True)
            td["loss_qvalue"].backward()
            critic_optim.step()
            sarsa.update_target_params()
            sarsa_bar.update()
            k = step - p.bc_steps
            if k % p.log_every == 0 or k == p.sarsa_steps - 1:
                logger.log_scalar("loss_sarsa", td["loss_qvalue"].item(), step=step)
                logger.log_scalar("q_mean", td["state_action_value"].mean().item(), step=step)
        if (step + 1) % p.checkpoint_every == 0 and step + 1 < total:
            checkpoint(step + 1)
    for bar in (bc_bar, sarsa_bar):
        if bar is not None:
            bar.close()

    save_learner_state(out / "learner.pt", actor=actor, sac_loss=sac_loss,
                       config=fingerprint(cfg), mpc_dataset=dataset_id, settings=settings)
    summary = dict(bc_steps=p.bc_steps, sarsa_steps=p.sarsa_steps, wall_s=wall_before + time.perf_counter() - start,
                   transitions=len(mpc_data), mpc_dataset=dataset_id)
    write_json(out / "summary.json", summary)
    if store.root.exists():
        shutil.rmtree(store.root)  # learner.pt holds the result: the generations were only for a resume
    return summary


@hydra.main(config_path="config", config_name="pretrain", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(pretrain(cfg))


if __name__ == "__main__":
    main()
