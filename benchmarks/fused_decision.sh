#!/usr/bin/env bash
# The measurement behind removing the fused numba kernel: end-to-end process wall of
# `python -m gpi_jax.solve` with the fused kernel against the XLA windows kernel, at the last
# commit that had both, alone and with one competing busy process, kernels taking turns.
# Usage: benchmarks/fused_decision.sh OLD_CHECKOUT OUT.csv   (OLD_CHECKOUT: a worktree of 8471736)
set -euo pipefail
old=$1; out=$2; reps=${REPS:-3}
export XDG_CACHE_HOME=$(mktemp -d)
cd "$old"
echo "load,grid,kernel,rep,wall_s" > "$out"
run() {  # load grid kernel rep
    local t0 t1
    t0=$(date +%s.%N)
    python -m gpi_jax.solve $2 --kernel "$3" --out "$XDG_CACHE_HOME/t.h5" --no-progress > /dev/null
    t1=$(date +%s.%N)
    echo "$1,$2,$3,$4,$(python -c "print(round($t1 - $t0, 3))")" >> "$out"
}
for grid in "--nx 41" "--nx 41 --nth 161"; do
    for k in fused windows; do run warmup "$grid" "$k" 0; done  # fill the compile cache
done
for load in alone busy; do
    pid=""
    if [ "$load" = busy ]; then python -c "while True: pass" & pid=$!; fi
    for grid in "--nx 41" "--nx 41 --nth 161"; do
        for rep in $(seq 1 "$reps"); do
            for k in fused windows; do run "$load" "$grid" "$k" "$rep"; done
        done
    done
    [ -n "$pid" ] && kill "$pid"
done
