#!/usr/bin/env bash
# The tracking table policy's predicted collisions against the simulator's, over held-out seeds 50-249:
# the problem's noise, then its sigma doubled. Output: docs/data/collision_check.txt.
#   bash benchmarks/collision_check.sh > docs/data/collision_check.txt
set -euo pipefail
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
for sigma in default 0.08,0.08,0.008; do
  flags=()
  [ "$sigma" = default ] || flags=(--sigma "$sigma")
  echo "== sigma $sigma"
  echo "\$ python -m gpi_jax.solve --nx 41 ${flags[*]} --probability-horizon 20"
  python -m gpi_jax.solve --nx 41 "${flags[@]}" --probability-horizon 20 --out "$dir/t.h5" --no-progress --force
  echo "\$ python -m cec.compare --table T --controllers gpi,cec --seeds 200 --first-seed 50"
  python -m cec.compare --table "$dir/t.h5" --controllers gpi,cec --seeds 200 --first-seed 50 --out "$dir/c" \
    --no-progress | grep -v "^wrote"
done
