"""How steeply do a learner's critics rise off the MPC data, in the direction its actor would move?

For each learner (the first one's actor gives the reference actions: the BC actor's mean on every state of an MPC
dataset), the critic ensemble's mean Q at those actions and after a step of 0.05, 0.1 and 0.2 (rms per joint,
action units) along the ensemble mean's action gradient there, the members' spread at each point, and where the
gradient points: towards the MPC's recorded action, or outwards (the sign of the action: larger joint targets).
A steep rise shared by every member is a slope that the SAC actor climbs online and that no ensemble minimum or
spread penalty sees (experiments/collapse).

    python experiments/critic_conservatism/slope_probe.py --mpc-data /work/runs/cql/probe70003 \\
        pretrained=examples/rotation/pretrained/hex45_seed0.pt sarsa=/work/runs/cql/probe70003/refine_w0/learner.pt \\
        --out experiments/critic_conservatism/results/slope_probe_seed70003
Writes <out>.json and <out>.md; the last line is the summary.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "collapse"))
from collapse_diagnosis import load, mean_action, mpc_states, named_learners  # noqa: E402  (as the collapse study)

from torchrl_mpc.persistence import mpc_dataset_path, write_json  # noqa: E402

STEPS = (0.05, 0.1, 0.2)


def members_q(loss, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``[E, N]``: every member's Q."""
    return loss._ensemble.forward_members(torch.cat([obs, action], -1), loss._critic_params(detach=True)).squeeze(-1)


def probe(loss, obs: torch.Tensor, reference: torch.Tensor, mpc_action: torch.Tensor) -> dict:
    at = reference.clone().requires_grad_(True)
    members_q(loss, obs, at).mean(0).sum().backward()
    grad = at.grad
    uphill = grad / grad.pow(2).mean(-1, keepdim=True).sqrt().clamp_min(1e-12)
    cos = torch.nn.functional.cosine_similarity
    with torch.no_grad():
        q0 = members_q(loss, obs, reference)
        row = dict(q_at_reference=round(float(q0.mean()), 2), member_std_at_reference=round(float(q0.std(0).mean()), 2),
                   q_at_mpc_actions=round(float(members_q(loss, obs, mpc_action).mean()), 2),
                   dq_da_rms=round(float(grad.pow(2).mean().sqrt()), 2),
                   cos_to_mpc_action=round(float(cos(grad, mpc_action - reference, dim=-1).mean()), 3),
                   cos_outwards=round(float(cos(grad, reference.sign(), dim=-1).mean()), 3))
        for step in STEPS:
            q = members_q(loss, obs, (reference + step * uphill).clamp(-1, 1))
            row[f"rise_at_{step}"] = round(float((q - q0).mean()), 2)
            row[f"member_std_at_{step}"] = round(float(q.std(0).mean()), 2)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("learners", nargs="+", help="NAME=PATH (a learner file), the first one's actor = reference")
    parser.add_argument("--mpc-data", type=Path, required=True, help="a run_dir with mpc_data/dataset")
    parser.add_argument("--out", type=Path, required=True, help="output path without suffix (.json and .md)")
    args = parser.parse_args()
    named = named_learners(parser, args.learners, files_only=True)
    obs, mpc_action = mpc_states(parser, args.mpc_data)
    reference = None
    rows = {}
    for name, path in named.items():
        actor, loss = load(Path(path))
        if reference is None:
            reference = mean_action(actor, obs)
        rows[name] = dict(path=path, **probe(loss, obs, reference, mpc_action))
    result = dict(mpc_data=str(mpc_dataset_path(args.mpc_data)), states=len(obs), reference=next(iter(named)),
                  learners=rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out.with_suffix(".json"), result)
    head = ("| learner | Q at the BC actions | rise after 0.05 / 0.1 / 0.2 uphill | member std there (0 / 0.1 / 0.2) "
            "| cos to the MPC action | cos outwards |")
    lines = [f"# Slope of the critics off the MPC data ({len(obs)} states of `{args.mpc_data}`)", "",
             f"`python {' '.join(Path(a).as_posix() if i == 0 else a for i, a in enumerate(sys.argv))}`", "",
             "Reference actions: the BC mean of the first learner's actor. A step is in action units, rms per joint, "
             "along the ensemble mean's action gradient at the reference action.", "", head,
             "|" + "---|" * 6]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['q_at_reference']} | {r['rise_at_0.05']:+} / {r['rise_at_0.1']:+} / "
                     f"{r['rise_at_0.2']:+} | {r['member_std_at_reference']} / {r['member_std_at_0.1']} / "
                     f"{r['member_std_at_0.2']} | {r['cos_to_mpc_action']} | {r['cos_outwards']} |")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("; ".join(f"{n}: rise after 0.1 uphill {r['rise_at_0.1']:+}" for n, r in rows.items()))


if __name__ == "__main__":
    main()
