#!/usr/bin/env bash
# The tracking solve command, an earlier checkout against this one (residual rule, then span rule), taking
# turns, each with its own warm compile cache; prints each run's solver, rule and time lines:
#   bash benchmarks/tracking_turns.sh /tmp/old 3 > docs/data/tracking_turns.txt
set -euo pipefail
old=$(cd "$1" && pwd)
new=$(cd "$(dirname "$0")/.." && pwd)
rounds=${2:-3}
out=$(mktemp -d)
run() {  # tree label grid flags...
  local root=$1 label=$2 grid=$3; shift 3
  local t0 t1
  t0=$(date +%s.%N)
  (cd "$root" && PYTHONPATH=$root python -m gpi_jax.solve $grid --no-progress --compile-cache "$out/cache_$label" \
    --out "$out/$label${grid// /_}.h5" "$@" | grep -E "^(solver|residual|span|time)" | sed "s/^/$label $grid | /")
  t1=$(date +%s.%N)
  echo "$label $grid | process $(python -c "print(round($t1 - $t0, 2))") s"
}
for grid in "--nx 41" "--nx 41 --nth 161"; do
  for tree in old new; do run "$([ $tree = old ] && echo "$old" || echo "$new")" "$tree" "$grid" > /dev/null; done
  run "$new" span "$grid" --stopping span > /dev/null  # fills each compile cache: the timed runs are warm
  for _ in $(seq "$rounds"); do
    run "$old" old "$grid"
    run "$new" new "$grid"
    run "$new" span "$grid" --stopping span
  done
done
