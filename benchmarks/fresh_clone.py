"""The README's two set-up commands on a fresh clone, timed as a new user would meet them.

Clones the repository (its committed ``HEAD``) into a temporary folder, reads the README's two ``bash``
blocks (the main job and the tests), runs each there with ``bash -c`` and times it, install included (the
second command's install reuses the ``.venv`` the first one built, as a user running both would). Beside
the times it records the machine's speed (the plant's MuJoCo model stepped alone, one core, as
``benchmarks/realtime.py`` does) and the load average, so figures from other machines can be compared.

    python benchmarks/fresh_clone.py                 # both commands (about half an hour on a small machine)
    python benchmarks/fresh_clone.py --only tests    # reruns that row; the other one stays as it was
    python benchmarks/fresh_clone.py --only main_job --load 2   # a machine about half as fast: two busy loops beside it
    python benchmarks/fresh_clone.py --only main_job --load 2 --main-job-args train:learner.threads=null \
        --out /tmp/threads_null.json                    # the same with torch's default threads (an A/B)

With ``--load N`` (N CPU-bound processes for as long as it runs, as ``benchmarks/realtime.py --load`` does) the raw
MuJoCo rate is measured with them running, so the file says how slow the emulated machine was; it writes
``fresh_clone_load<N>.json``.

Last line: ``main_job_min: X tests_min: Y raw_mujoco_x: Z``; writes ``benchmarks/results/fresh_clone.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("main_job", "tests")


def readme_commands(readme: str) -> list[str]:
    """The README's ``bash`` blocks: exactly two, the main job's and the tests' (anything else is an error)."""
    blocks = [b.strip() for b in re.findall(r"```bash\n(.*?)```", readme, flags=re.S)]
    if len(blocks) != 2:
        raise SystemExit(f"README.md holds {len(blocks)} bash blocks; it must hold exactly two set-up commands")
    return blocks


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=NAMES, default=None, help="run one of the two commands")
    parser.add_argument("--out", type=Path, default=None,
                        help="default: benchmarks/results/fresh_clone.json, or fresh_clone_load<N>.json with --load N")
    parser.add_argument("--load", type=int, default=0, help="CPU-bound processes to run beside it (0: none)")
    parser.add_argument("--main-job-args", default="",
                        help="appended to the README's main-job command, for an A/B on the same machine (e.g. "
                             "'train:learner.threads=null': torch's default threads); its row records the command run")
    args = parser.parse_args(argv)
    if args.load < 0:
        parser.error(f"--load {args.load} is not allowed: it must be >= 0")
    if args.out is None:
        args.out = ROOT / "benchmarks" / "results" / ("fresh_clone.json" if not args.load else
                                                      f"fresh_clone_load{args.load}.json")
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from realtime import busy_loops, raw_realtime_factor

    load = os.getloadavg()  # other work on the machine, before ours starts
    with busy_loops(args.load):
        return _run(args, raw_realtime_factor(), load)  # the raw rate with the loops running: the emulated machine's


def _run(args, raw: float, load) -> dict:
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = dict(commit=commit, raw_mujoco_realtime_factor=round(raw, 1), load_average_before=[round(x, 2) for x in load],
                  cpu=platform.processor() or platform.machine(), cpu_count=os.cpu_count(), load_processes=args.load,
                  commands={})
    with tempfile.TemporaryDirectory(prefix="fresh_clone_") as tmp:
        clone = Path(tmp) / "torchrl_mpc"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        for name, command in zip(NAMES, readme_commands((clone / "README.md").read_text())):
            if args.only and name != args.only:
                continue
            if name == "main_job" and args.main_job_args:
                command = f"{command} {args.main_job_args}"
            t0 = time.perf_counter()
            proc = subprocess.run(["bash", "-c", command], cwd=clone, capture_output=True, text=True)
            minutes = (time.perf_counter() - t0) / 60
            # stdout's last lines hold the outcome (pytest's summary, the main job's headline); stderr's the warnings
            tail = proc.stdout.strip().splitlines()[-3:]
            result["commands"][name] = dict(command=command, minutes=round(minutes, 2), returncode=proc.returncode,
                                            last_lines=tail, stderr_last_lines=proc.stderr.strip().splitlines()[-3:],
                                            # each row keeps its own machine figures: --only reruns one row
                                            commit=commit, raw_mujoco_realtime_factor=result["raw_mujoco_realtime_factor"],
                                            load_average_before=result["load_average_before"],
                                            date=time.strftime("%Y-%m-%d"))
            print(f"{name}: {minutes:.1f} min, rc {proc.returncode}: {tail[-1] if tail else ''}")
    result["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    if args.only and args.out.exists():  # keep the other command's row, with the machine figures it was taken with
        kept = json.loads(args.out.read_text()).get("commands", {})
        result["commands"] = {**{k: v for k, v in kept.items() if k != args.only}, **result["commands"]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    times = {name: result["commands"].get(name, {}).get("minutes") for name in NAMES}
    print(f"main_job_min: {times['main_job']} tests_min: {times['tests']} raw_mujoco_x: {result['raw_mujoco_realtime_factor']}")
    if any(c["returncode"] for c in result["commands"].values()):
        raise SystemExit("a README command failed on the fresh clone: see " + str(args.out))
    return result


if __name__ == "__main__":
    main()
