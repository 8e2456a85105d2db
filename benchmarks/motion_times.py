"""Solve time of each built-in motion against the unicycle's, in fresh processes taking turns.

    python benchmarks/motion_times.py --out docs/data/motion_times.csv

Runs ``python -m gpi_jax.solve --nx 41 --motion M`` for every motion, ``--rounds`` times in turn (the
compile cache warm after the first round), and writes each run's process wall time and the solver's
own ``passes`` time; the summary prints each motion's median over the unicycle's median of the same run.
"""

from __future__ import annotations

import argparse
import csv
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MOTIONS = {"unicycle": [], "bicycle": ["--steer-max", "0.6"], "unicycle_exact": [], "dubins": []}


def one_run(motion: str, extra: list[str], nx: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "gpi_jax.solve", "--nx", str(nx), "--motion", motion, *extra, "--out", str(out),
           "--force", "--no-progress"]
    t0 = time.perf_counter()
    run = subprocess.run(cmd, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    passes = float(re.search(r"passes ([0-9.]+) s", run.stdout).group(1))
    build = float(re.search(r"build ([0-9.]+) s", run.stdout).group(1))
    return {"motion": motion, "nx": nx, "wall_s": round(wall, 3), "build_s": build, "passes_s": passes}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/data/motion_times.csv"))
    ap.add_argument("--nx", type=int, default=41)
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for motion, extra in MOTIONS.items():
                row = {"round": r, **one_run(motion, extra, args.nx, Path(tmp) / f"{motion}.h5")}
                rows.append(row)
                print(row, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    warm = [row for row in rows if row["round"] > 0]
    base = statistics.median(row["wall_s"] for row in warm if row["motion"] == "unicycle")
    for motion in MOTIONS:
        med = statistics.median(row["wall_s"] for row in warm if row["motion"] == motion)
        print(f"{motion:>15}: median warm wall {med:.2f} s, {med / base:.2f}x the unicycle")


if __name__ == "__main__":
    main()
