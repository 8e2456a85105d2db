"""The CEC's frontier: mean C against collision rate as the back-off or the chance bound varies.

Reads the rows of ``benchmarks/tune_cec.py`` run on held-out seeds (one file per family) and draws
both families in one plot::

    python benchmarks/tune_cec.py --margin 0.05 --backoff 2.0 2.5 2.75 3.0 --seeds 50 --first-seed 50 \\
        --out docs/data/frontier_backoff.json
    python benchmarks/tune_cec.py --table T.h5 --margin 0 --backoff 0 --chance 0.002 0.003 0.005 0.01 \\
        --seeds 50 --first-seed 50 --out docs/data/frontier_chance.json
    python benchmarks/frontier.py docs/data/frontier_backoff.json docs/data/frontier_chance.json \\
        --out docs/figures/frontier.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rows", type=Path, nargs="+", help="tune_cec.py outputs")
    ap.add_argument("--out", type=Path, default=Path("frontier.png"))
    args = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for path in args.rows:
        rows = json.loads(path.read_text())["rows"]
        chance = any(r.get("chance") for r in rows)
        steps = [r["seeds"] * 240 for r in rows]
        rate = [1e3 * r["seeds_collision_steps"] / n for r, n in zip(rows, steps, strict=True)]
        C = [r["seeds_C_mean"] for r in rows]
        label = "chance constraint (delta)" if chance else "back-off (sigma sqrt(t))"
        ax.plot(rate, C, "o-", label=label)
        for r, x, y in zip(rows, rate, C, strict=True):
            ax.annotate(f"{r['chance']:g}" if chance else f"{r['backoff']:g}", (x, y), textcoords="offset points",
                        xytext=(5, 4), fontsize=8)
    first = json.loads(args.rows[0].read_text())["rows"][0]
    ax.set_xlabel("collision steps per 1000 steps")
    ax.set_ylabel("mean C")
    ax.set_title(f"CEC on held-out seeds {first['first_seed']}-{first['first_seed'] + first['seeds'] - 1}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
