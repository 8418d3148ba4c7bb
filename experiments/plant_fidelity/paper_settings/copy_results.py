"""Copy the paper-settings runs' small result files into ``results/`` (the fidelity table reads them there).

    .venv/bin/python experiments/plant_fidelity/paper_settings/copy_results.py /work/runs/fidelity
    .venv/bin/python experiments/plant_fidelity/fidelity_table.py      # then regenerate docs/fidelity.md

Copies what ``examples/results/make_results.py`` copies for every rotation experiment (each ``online/*_seed*``
run's evaluations.csv, summary.json, final.json, drop rows; the MPC dataset's summary.json), so a stopped or
unfinished run is copied as far as it got: its evaluations.csv says how many online minutes it reached.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2] / "examples" / "results"))
from make_results import copy_runs  # noqa: E402  (the report's own copier: the same files, the same layout)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path, help="the RUN_DIR of chain.sh and more.sh")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    args = parser.parse_args(argv)
    if not (args.run_dir / "online").is_dir():
        sys.exit(f"{args.run_dir} has no online/ runs: run chain.sh first")
    copy_runs(str(args.run_dir.resolve()), args.out)
    print(f"copied to {args.out}: {', '.join(sorted(p.name for p in args.out.iterdir()))}")


if __name__ == "__main__":
    main()
