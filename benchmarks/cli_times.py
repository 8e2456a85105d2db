"""End-to-end process wall time of the solve command line, as a user runs it, alone and beside a busy process.

Each grid is solved by ``python -m gpi_jax.solve`` in a fresh process: the first run of a grid with
an empty compile cache ("cold"), then ``--reps`` runs with it warm. Then the same again with one
competing busy process (a Python spin loop) on the machine. One CSV row per run: load, grid,
cache state, process wall, and the command's own split (build, compile, passes, write) and peak
memory.

    python benchmarks/cli_times.py --out docs/data/cli_times.csv
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GRIDS = ("--nx 41", "--nx 41 --nth 161", "--nx 81 --nth 161")
_TIME = re.compile(r"time +([0-9.]+) s total: build ([0-9.]+) s, compile ([0-9.]+) s, passes ([0-9.]+) s, "
                   r"write ([0-9.]+) s")
_PEAK = re.compile(r"peak memory ([0-9.]+) GiB")


def run_once(grid: str, cache: str, table: str) -> dict:
    """One solve in a fresh process; its wall time and the command's own report."""
    env = dict(os.environ, XDG_CACHE_HOME=cache)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "gpi_jax.solve", *grid.split(), "--no-progress", "--out", table],
                         capture_output=True, text=True, env=env, check=True).stdout
    wall = time.perf_counter() - t0
    row = {"wall_s": round(wall, 3)}
    if m := _TIME.search(out):
        row.update(zip(("inside_s", "build_s", "compile_s", "passes_s", "write_s"), map(float, m.groups()),
                       strict=True))
    if m := _PEAK.search(out):
        row["peak_gib"] = float(m.group(1))
    return row


def series(load: str, grids, reps: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as folder:
        for grid in grids:
            for i in range(reps + 1):
                row = dict(load=load, grid=grid, cache="cold" if i == 0 else "warm",
                           **run_once(grid, cache, str(Path(folder) / f"{grid.replace(' ', '')}.h5")))
                print(row, flush=True)
                rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="CSV file to write")
    ap.add_argument("--reps", type=int, default=2, help="warm runs per grid")
    ap.add_argument("--grids", nargs="+", default=list(GRIDS))
    ap.add_argument("--no-busy", action="store_true", help="skip the series beside a busy process")
    args = ap.parse_args()
    rows = series("alone", args.grids, args.reps)
    if not args.no_busy:
        spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            rows += series("busy", args.grids, args.reps)
        finally:
            spin.kill()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(args.out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
