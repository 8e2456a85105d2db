"""Paired differences of C between the controllers of two ``gpi-compare`` runs on the same seeds.

``gpi-compare`` pairs every controller with the CEC of the same run. To pair a controller of one run
(e.g. ``--chance``) with one of another (today's defaults), both runs must have the same seeds; each
seed's noise is the same in both, so the per-seed differences are paired::

    python benchmarks/paired_runs.py A/compare.json:cec B/compare.json:cec B/compare.json:hybrid \\
        --against A/compare.json:cec --out docs/data/paired.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import write_report  # noqa: E402


def _runs(spec: str) -> tuple[str, np.ndarray, list[int]]:
    path, _, name = spec.rpartition(":")
    data = json.loads(Path(path).read_text())
    return spec, np.asarray(data["per_seed"][name]["C"], float), list(data["seeds"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="FILE:CONTROLLER of compare.json files")
    ap.add_argument("--against", required=True, help="FILE:CONTROLLER every run is paired with")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    base_name, base, base_seeds = _runs(args.against)
    rows = []
    for spec in args.runs:
        name, c, seeds = _runs(spec)
        if c.shape != base.shape or seeds != base_seeds:
            raise SystemExit(f"{spec} ran other seeds than {args.against}")
        d = c - base
        half = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / math.sqrt(d.size))
        rows.append(dict(run=name, against=base_name, mean_C=float(c.mean()), mean_diff=float(d.mean()),
                         lo=float(d.mean()) - half, hi=float(d.mean()) + half, lower_on=int(np.sum(d < 0)),
                         seeds=int(d.size)))
    write_report(dict(rows=rows, command="python benchmarks/paired_runs.py "
                      + " ".join(argv if argv is not None else sys.argv[1:])), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
