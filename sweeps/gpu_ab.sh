#!/usr/bin/env bash
# GPU measurements of issue 8: one paper-preset learn trial per primitive (stage
# benchmark) and the unrolling A/B of the rollout value-and-gradient.
# Usage: bash sweeps/gpu_ab.sh [PRIMITIVES]   (on the GPU machine, wheels installed)
set -u
prims=${1:-fit,insertion}
run() { local tag=$1 lim=$2 t0; t0=$(date +%s); shift 2
  echo "=== $tag"; timeout "$lim" "$@" 2>&1 | grep -v -i -E "warn"
  echo "=== $tag wall $(( $(date +%s) - t0 )) s"; }
IFS=, read -ra P <<< "$prims"
run "stages ${P[0]}" 300 python3 -m sweeps.benchmark_stages --preset paper --primitives "${P[0]}" --reps 1
for dims in low; do
  for u in 0 8; do
    run "$dims unroll $u" 100 python3 -m sweeps.benchmark_kernels --dims $dims --sizes 330 --batches 60 --skip-fit --reps 3 --unroll $u
  done
done
for p in "${P[@]:1}"; do run "stages $p" 300 python3 -m sweeps.benchmark_stages --preset paper --primitives "$p" --reps 1; done
