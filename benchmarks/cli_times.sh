#!/usr/bin/env bash
# End-to-end wall time and peak memory of the solve CLI, as a user runs it: a fresh compile cache
# first (the first run compiles, the next ones load), then each grid with the default and the
# windows kernel. Usage: bash benchmarks/cli_times.sh [OUT_DIR]   (default benchmarks/out/cli)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-benchmarks/out/cli}
mkdir -p "$out"
export XDG_CACHE_HOME
XDG_CACHE_HOME=$(mktemp -d)
table=$(mktemp -d)/t.h5
log="$out/cli_times.txt"
: > "$log"
run() {
  echo "== python -m gpi_jax.solve $*" | tee -a "$log"
  /usr/bin/time -f "process wall %e s, peak %M KB" python -m gpi_jax.solve --no-progress --out "$table" "$@" 2>&1 \
    | grep -E "^(solver|time|peak memory)|process wall" | tee -a "$log"
}
run --nx 41  # compile cache empty
run --nx 41
run --nx 41
run --nx 41 --kernel windows
run --nx 41 --kernel windows
run --nx 41 --nth 161
run --nx 41 --nth 161
run --nx 41 --nth 161 --kernel windows
run --nx 81 --nth 161
run --nx 81 --nth 161
run --nx 81 --nth 161 --kernel windows
rm -rf "$XDG_CACHE_HOME" "$(dirname "$table")"
echo "wrote $log"
