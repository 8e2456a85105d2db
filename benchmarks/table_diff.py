"""How far two tables of the same problem and grid are apart: values, and greedy controls up to ties.

For every state whose greedy control differs, both controls' Q-values are recomputed in float64 from
the first table's ``V_{k+1}`` (:func:`gpi_jax.dp.bellman.q_values_step`, the direct sums) and the
difference is called a tie when the two Q-values are within ``--tie`` of each other relative to
``max |V|`` (float32 rounding of a backup is about 1e-7 of it). Writes a small JSON summary.

    python benchmarks/table_diff.py A.h5 B.h5 --out docs/data/table_diff.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from report import write_report  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--tie", type=float, default=1e-6, help="Q gap counted as a tie, relative to max |V|")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--a-raw", action="store_true",
                    help="read A's value and policy_index datasets only (a table of an older format version, "
                         "of the same problem and grid as B)")
    args = ap.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from gpi_jax import build_model, load_table
    from gpi_jax.dp.bellman import q_values_step

    tb = load_table(args.b)
    if args.a_raw:
        import dataclasses

        import h5py

        with h5py.File(args.a, "r") as f:
            ta = dataclasses.replace(tb, value=f["value"][()], policy_index=f["policy_index"][()], path=str(args.a))
    else:
        ta = load_table(args.a)
    if ta.value.shape != tb.value.shape:
        raise SystemExit(f"tables of different shapes: {ta.value.shape} and {tb.value.shape}")
    scale = float(np.abs(ta.value).max())
    dv = np.abs(ta.value.astype(np.float64) - tb.value)
    diff = np.argwhere(ta.policy_index != tb.policy_index)
    model = build_model(ta.problem, ta.grid, quad_nodes=int(ta.model["quad_nodes"]), dtype="float64")
    T = ta.value.shape[0]
    gaps = []
    for k in np.unique(diff[:, 0]) if len(diff) else []:
        q = np.asarray(q_values_step(model, jnp.asarray(ta.value[(k + 1) % T], jnp.float64), jnp.int32(k)))
        q = q.reshape(q.shape[:3] + (-1,))
        for _, i, j, l in diff[diff[:, 0] == k]:
            gaps.append(abs(q[i, j, l, ta.policy_index[k, i, j, l]] - q[i, j, l, tb.policy_index[k, i, j, l]]))
    gaps = np.asarray(gaps) / scale
    out = dict(a=str(args.a), b=str(args.b), states=int(ta.value.size), max_abs_V=scale,
               max_abs_diff=float(dv.max()), max_rel_diff=float(dv.max() / scale),
               policy_differs=int(len(diff)), policy_ties=int((gaps <= args.tie).sum()),
               largest_q_gap_rel=float(gaps.max()) if gaps.size else 0.0, tie_rel=args.tie)
    write_report(out, args.out)


if __name__ == "__main__":
    main()
