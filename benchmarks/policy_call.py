"""Wall time of one table-policy call, as a closed loop makes it (``policy(k, state)`` from numpy).

    python benchmarks/policy_call.py TABLE.h5 LABEL

Prints the best of 5 rounds of 4,000 calls: the compiled lookup alone (``jit``) and the whole call
(``full``: the state's checks, the lookup, the transfer back). Run it in turns with another checkout
(``PYTHONPATH=/path/to/other python benchmarks/policy_call.py ...``) and compare ratios.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def _best(fn, n: int = 4000, rounds: int = 5) -> float:
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n * 1e3)
    return best


def main() -> None:
    from gpi_jax import load_policy

    path, label = sys.argv[1], sys.argv[2]
    pol = load_policy(path)
    x = np.array([1.5, 0.1, 1.6], np.float32)
    for _ in range(200):
        pol(3, x)
    jit = _best(lambda: pol._single(np.int32(3), x))  # noqa: SLF001 - the compiled part alone
    print(f"{label}: ms per call, best of 5: jit {jit:.4f} full {_best(lambda: pol(3, x)):.4f}")


if __name__ == "__main__":
    main()
