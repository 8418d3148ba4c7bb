"""What changed in a learner that stopped rotating? Compare learners on the states of an MPC dataset.

For each learner (the pretrained one first, then later checkpoints of one run): its mean action on every
MPC state (distance from the first learner's, mean |action|, share of saturated joints, error against the
MPC's own action), each learner's critic ensemble on every learner's actions, the critic's action gradient
at the first learner's actions (its size, and its mean over states: a consistent sign across states is a
direction the actor is pushed in everywhere), and the largest parameter change of the actor.

    python experiments/collapse/collapse_diagnosis.py --mpc-data runs/demo \\
        pretrained=examples/rotation/pretrained/hex45_seed0.pt \\
        min3=runs/demo/online/full_seed0/checkpoint/gen-00000004/learner.pt \\
        min4=runs/demo/online/full_seed0/checkpoint/gen-00000005/learner.pt \\
        --replay runs/demo/online/full_seed0/checkpoint/gen-00000005/replay/online/chunk-00000.pt
Writes --out (JSON); the last line is the summary.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mpc.persistence import CheckpointError, load_learner_state, load_mpc_buffer, mpc_dataset_path, write_json
from torchrl_mpc.modules import make_actor, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss

HERE = Path(__file__).resolve().parent  # this experiment's folder: its results are written beside it


def load(path: Path):
    actor = make_actor(60, 16)
    loss = EnsembleSACLoss(actor, make_critic(60, 16, num_cells=(256, 256), ensemble_size=10), target_entropy=-16)
    load_learner_state(path, actor=actor, sac_loss=loss)
    return actor, loss


def mean_action(actor, observations: torch.Tensor) -> torch.Tensor:
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(TensorDict({"observation": observations}, [len(observations)]))["action"]


def q_values(loss, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """The ensemble's mean Q per state (what the SAC actor loss climbs)."""
    x = torch.cat([observations, actions], -1)
    return loss._ensemble.forward_members(x, loss._critic_params(detach=True)).squeeze(-1).mean(0)


def named_learners(parser: argparse.ArgumentParser, items: list[str], *, minimum: int = 1,
                   files_only: bool = False) -> dict[str, str]:
    """``NAME=PATH`` arguments as ``{name: path}``, each path present (a file, or also a checkpoint/ directory unless
    ``files_only``); anything else stops with ``parser.error`` naming it."""
    named = dict(item.split("=", 1) for item in items if "=" in item)
    if len(named) != len(items) or len(named) < minimum:
        parser.error(f"give {'two or more ' if minimum >= 2 else ''}learners as NAME=PATH, got {items}")
    for name, path in named.items():
        if files_only and not Path(path).is_file():
            parser.error(f"learner {name}: {path} is not a file")
        if not Path(path).exists():
            parser.error(f"learner {name}: {path} does not exist")
    return named


def mpc_steps(parser: argparse.ArgumentParser, run_dir: Path) -> TensorDict:
    """Every step of ``run_dir``'s MPC dataset, one TensorDict (one torch thread from here on); a missing or damaged
    dataset stops with ``parser.error``."""
    try:
        buffer, _ = load_mpc_buffer(run_dir)
    except (FileNotFoundError, CheckpointError) as error:
        parser.error(str(error))
    torch.set_num_threads(1)
    return buffer[: len(buffer)]


def mpc_states(parser: argparse.ArgumentParser, run_dir: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """``(observations, MPC actions)`` of every step in ``run_dir``'s MPC dataset (:func:`mpc_steps`)."""
    data = mpc_steps(parser, run_dir)
    return data["observation"], data["action"]


def online_replay(path: Path, learners: dict) -> dict:
    """Per controller (policy 0, MPC 1): rows, reward per step, drops, full rotations, and each learner's mean Q
    at the recorded actions on those states."""
    data = torch.load(path, weights_only=True)
    obs, action = data["observation"], data["action"]
    controller, reward = data["controller"].reshape(-1), data["next.reward"].reshape(-1)
    out = {}
    for code, name in ((0, "policy"), (1, "mpc")):
        rows = controller == code
        if not rows.any():
            continue
        out[name] = dict(rows=int(rows.sum()), reward_per_step=round(float(reward[rows].mean()), 3),
                         drops=int((reward[rows] == -50.0).sum()),  # the task's drop reward (it terminates)
                         rotations=int((reward[rows] > 100.0).sum()))  # a step earning the 200 success bonus
        with torch.no_grad():
            out[name]["q_at_recorded_actions"] = {
                learner: round(float(q_values(loss, obs[rows], action[rows]).mean()), 1)
                for learner, (_, loss) in learners.items()}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("learners", nargs="+", help="NAME=PATH (a learner file or a checkpoint/ directory), first = reference")
    parser.add_argument("--mpc-data", type=Path, required=True, help="a run_dir with mpc_data/dataset")
    parser.add_argument("--replay", type=Path, default=None,
                        help="a checkpoint generation's online replay chunk (gen-*/replay/online/chunk-00000.pt): "
                             "what each controller collected, and each learner's Q on those states")
    parser.add_argument("--out", type=Path, default=HERE / "diagnosis.json")
    args = parser.parse_args()
    named = named_learners(parser, args.learners, minimum=2)
    obs, mpc_action = mpc_states(parser, args.mpc_data)

    learners = {name: load(Path(path)) for name, path in named.items()}
    actions = {name: mean_action(actor, obs) for name, (actor, _) in learners.items()}
    ref = next(iter(learners))
    ref_params = dict(learners[ref][0].named_parameters())
    rows = {}
    for name, (actor, loss) in learners.items():
        a = actions[name]
        with torch.no_grad():
            critic = {f"q_at_{other}_actions": round(float(q_values(loss, obs, actions[other]).mean()), 1) for other in actions}
            critic["q_at_mpc_actions"] = round(float(q_values(loss, obs, mpc_action).mean()), 1)
        at = actions[ref].clone().requires_grad_(True)
        q_values(loss, obs, at).sum().backward()
        grad = at.grad
        rows[name] = dict(
            path=named[name],
            action_rms_change_from_reference=round(float((a - actions[ref]).pow(2).mean().sqrt()), 3),
            mean_abs_action=round(float(a.abs().mean()), 3),
            saturated_share=round(float((a.abs() > 0.95).float().mean()), 3),
            error_to_mpc_action=round(float((a - mpc_action).abs().mean()), 3),
            max_actor_param_change=round(max(float((p - ref_params[k]).abs().max()) for k, p in actor.named_parameters()), 5),
            alpha=round(float(loss.alpha), 4),
            critic=critic,
            dq_da_rms=round(float(grad.pow(2).mean().sqrt()), 2),
            dq_da_mean_over_states=[round(float(v), 1) for v in grad.mean(0)],
            dq_da_consistency=round(float(grad.mean(0).norm() / grad.norm(dim=-1).mean()), 3),
        )
    result = dict(mpc_data=str(mpc_dataset_path(args.mpc_data)), states=len(obs), reference=ref, learners=rows)
    if args.replay is not None:
        result["online_replay"] = online_replay(args.replay, learners)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, result)
    print("; ".join(f"{n}: Q(own actions) {r['critic'][f'q_at_{n}_actions']}, "
                    f"action change {r['action_rms_change_from_reference']}, dQ/da consistency {r['dq_da_consistency']}"
                    for n, r in rows.items()))


if __name__ == "__main__":
    main()
