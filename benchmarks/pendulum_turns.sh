#!/usr/bin/env bash
# The pendulum's warm solves [ms] by method, this checkout and an earlier one taking turns, 3 rounds:
#   bash benchmarks/pendulum_turns.sh /tmp/old > docs/data/one_engine_pendulum_turns.txt
set -euo pipefail
old=$(cd "$1" && pwd)
new=$(cd "$(dirname "$0")/.." && pwd)
for _ in 1 2 3; do
  for k in old new; do
    if [ "$k" = old ]; then root=$old; else root=$new; fi
    (cd "$root" && PYTHONPATH=$root python "$new/benchmarks/one_engine.py" --pendulum-worker "$(mktemp -u).npz" | tail -1 |
      python -c "import json, sys; d = json.load(sys.stdin); print('$k', {m: round(v['warm_s'] * 1000, 1) for m, v in d.items()})")
  done
done
