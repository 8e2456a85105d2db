#!/usr/bin/env bash
# The pendulum's warm solve (benchmarks/pendulum_warm.py) in this checkout and an earlier one taking turns:
#   bash benchmarks/pendulum_old_new.sh OLD_CHECKOUT N ROUNDS > docs/data/pendulum_old_new.txt
set -euo pipefail
old=$(cd "$1" && pwd)
new=$(cd "$(dirname "$0")/.." && pwd)
n=${2:-301}
rounds=${3:-3}
echo "# bash benchmarks/pendulum_old_new.sh $1 $n $rounds   (old: $(git -C "$old" rev-parse --short HEAD), new: $(git -C "$new" rev-parse --short HEAD))"
for _ in $(seq "$rounds"); do
  for k in old new; do
    if [ "$k" = old ]; then root=$old; else root=$new; fi
    echo "$k $(PYTHONPATH=$root python "$new/benchmarks/pendulum_warm.py" "$n" | tail -1)"
  done
done
