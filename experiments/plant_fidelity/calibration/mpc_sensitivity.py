"""Which plant properties move the example MPC's speed and success? One factor at a time against hardware-like.

Each variant is a plant (a :class:`~torchrl_mpc.envs.RealityGap`) and, for a few, a twin that shares the
changed hand property. Every variant runs the same EPISODES rotation attempts of the example MPC
(``examples/rotation/config/mpc/cem_gait.yaml``, as ``collect_mpc_data.py`` builds it) on the same calibration
seeds (70000 + 1000 k: kept apart from every seed a reported result uses), so the variants see the same gap draws
(common random numbers). Speeds are in simulated time on the lockstep plant, so a busy machine changes nothing.

    nice -n 10 .venv/bin/python experiments/plant_fidelity/calibration/mpc_sensitivity.py [--episodes 5]
        [--variants nominal hardware-like ...] [--set w_overspeed=30 --out results/overspeed_30.json]

``--set KEY=VALUE`` overrides one of the example MPC's settings (a YAML value) for an MPC experiment; its results
go to their own ``--out``, which remembers the settings and refuses to resume under others.

Resumable: every finished episode is written to ``results/mpc_sensitivity.json`` at once, and a rerun skips the
episodes already there (delete a variant's entry to rerun it; a changed variant definition is refused until then).
Writes ``results/mpc_sensitivity.{json,csv,md}``; the markdown table is what the README shows.
"""
from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from omegaconf import OmegaConf

from torchrl_mpc.envs import DigitalTwin, make_env
from torchrl_mpc.modules import make_allegro_mpc
from variants import SEED_BASE, Variant, variants

ROOT = Path(__file__).resolve().parents[3]
HERE = Path(__file__).resolve().parent
MPC_CONFIG = ROOT / "examples" / "rotation" / "config" / "mpc" / "cem_gait.yaml"


def mpc_settings() -> dict:
    cfg = OmegaConf.to_container(OmegaConf.load(MPC_CONFIG))
    cfg.pop("_target_")
    return cfg


def episode(variant: Variant, k: int, settings: dict) -> dict:
    """One MPC rotation attempt (full 2*pi, drop, or the 900-step timeout) on a fresh plant of ``variant``."""
    seed = SEED_BASE + 1000 * k
    twin = DigitalTwin("hex45", timestep=settings["twin_timestep"], hand_model=variant.twin_model)
    mpc = make_allegro_mpc(twin, task="rotation", seed=seed, **settings)
    env = make_env("rotation", gap=variant.plant, seed=seed, max_episode_steps=900)
    t0 = time.perf_counter()
    with torch.no_grad():
        td = env.rollout(900, mpc, break_when_any_done=True)
    env.close()
    nxt = td["next"]
    steps = int(td.shape[0])
    psi_deg = float(np.degrees(nxt["psi"][-1].item()))
    success = bool(nxt["success"][-1])
    return dict(seed=seed, success=success, dropped=bool(nxt["dropped"][-1]), steps=steps, psi_deg=round(psi_deg, 1),
                rate_deg_s=round(psi_deg / (steps / 10), 2),
                speed_deg_s=round(360.0 / (steps / 10), 2) if success else None,
                plan_ms_p50=round(float(np.median(td["mpc_plan_ms"].numpy())), 1),
                wall_s=round(time.perf_counter() - t0, 1))


def summarise(variant: Variant, eps: list[dict]) -> dict:
    speeds = [e["speed_deg_s"] for e in eps if e["success"]]
    return dict(variant=variant.name, factor=variant.factor, source=variant.source, episodes=len(eps),
                successes=sum(e["success"] for e in eps), drops=sum(e["dropped"] for e in eps),
                timeouts=sum(not e["success"] and not e["dropped"] for e in eps),
                speed_deg_s=round(float(np.mean(speeds)), 1) if speeds else None,
                speed_min=round(min(speeds), 1) if speeds else None,
                speed_max=round(max(speeds), 1) if speeds else None,
                rate_deg_s=round(float(np.mean([e["rate_deg_s"] for e in eps])), 1),
                # the paper's kind of figure (20 turns in about 12 minutes): all rotation over all time
                aggregate_deg_s=round(sum(e["psi_deg"] for e in eps) / (sum(e["steps"] for e in eps) / 10), 1),
                sim_s=round(sum(e["steps"] for e in eps) / 10, 1))


def write_tables(store: dict, names: list[str], path: Path) -> None:
    rows = [store[n]["summary"] for n in names if n in store and store[n]["episodes"]]
    with open(path.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = ["| variant | factor (one at a time against hardware-like) | successes | drops | timeouts | "
             "speed of full turns (deg/s, mean [min, max]) | all rotation / all time (deg/s) | source |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        speed = "-" if r["speed_deg_s"] is None else f"{r['speed_deg_s']} [{r['speed_min']}, {r['speed_max']}]"
        lines.append(f"| `{r['variant']}` | {r['factor']} | {r['successes']}/{r['episodes']} | {r['drops']} | "
                     f"{r['timeouts']} | {speed} | {r['aggregate_deg_s']} | {r['source']} |")
    path.with_suffix(".md").write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--variants", nargs="+", default=None, help="variant names (default: all)")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "mpc_sensitivity.json")
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", help="MPC settings to override")
    args = parser.parse_args()
    table = variants()
    by_name = {v.name: v for v in table}
    names = args.variants or [v.name for v in table]
    unknown = set(names) - set(by_name)
    if unknown or args.episodes < 1:
        parser.error(f"need --episodes >= 1 and variants among {sorted(by_name)}; got {args.episodes}, {sorted(unknown)}")
    torch.set_num_threads(1)
    settings = mpc_settings()
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or key not in settings:
            parser.error(f"--set takes KEY=VALUE with KEY among {sorted(settings)}; got {item!r}")
        settings[key] = yaml.safe_load(value)
    store = json.loads(args.out.read_text()) if args.out.exists() else {}
    for name, entry in store.items():  # summaries written by an older version of summarise: rebuilt from the episodes
        if name in by_name and entry["episodes"]:
            entry["summary"] = summarise(by_name[name], entry["episodes"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for name in names:
        variant = by_name[name]
        entry = store.setdefault(name, dict(definition=variant.describe(), episodes=[]))
        if entry["definition"] != variant.describe():
            raise SystemExit(f"variant {name!r} changed since its episodes were run: delete its entry in {args.out}")
        if entry["episodes"] and entry.get("mpc_settings", settings) != settings:
            raise SystemExit(f"{args.out} holds {name!r} run with other MPC settings: give another --out")
        for k in range(len(entry["episodes"]), args.episodes):
            entry["episodes"].append(episode(variant, k, settings))
            entry["summary"] = summarise(variant, entry["episodes"])
            entry["mpc_settings"] = settings
            args.out.write_text(json.dumps(store, indent=1) + "\n")
            print(name, k, entry["episodes"][-1], flush=True)
        entry["summary"] = summarise(variant, entry["episodes"])
        args.out.write_text(json.dumps(store, indent=1) + "\n")
        write_tables(store, [v.name for v in table], args.out)
    write_tables(store, [v.name for v in table], args.out)
    for v in table:
        if v.name in store:
            print(store[v.name]["summary"])


if __name__ == "__main__":
    main()
