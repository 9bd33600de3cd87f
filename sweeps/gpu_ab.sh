#!/usr/bin/env bash
# GPU measurements of issue 8: one paper-preset learn trial per primitive (stage
# benchmark, fused pair sums vs XLA) and the A/Bs of the rollout value-and-gradient
# that the session-6 profile points to (pair implementation; full-dim unrolling).
# Usage: bash sweeps/gpu_ab.sh [PRIMITIVES]   (on the GPU machine, wheels installed)
set -u
prims=${1:-fit,insertion}
run() { local tag=$1 lim=$2 t0; t0=$(date +%s); shift 2
  echo "=== $tag"; timeout "$lim" "$@" 2>&1 | grep -v -i -E "warn"
  echo "=== $tag wall $(( $(date +%s) - t0 )) s"; }
IFS=, read -ra P <<< "$prims"
run "check pair kernel" 60 python3 -m sweeps.check_pair_kernel
run "stages ${P[0]}" 300 python3 -m sweeps.benchmark_stages --preset paper --primitives "${P[0]}" --reps 1 --stages
K="python3 -m sweeps.benchmark_kernels --dims full --sizes 330 --batches 60 --skip-fit --reps 3"
run "full, fused pairs (profiled)" 120 $K --profile /tmp/prof
run "full, pairs in XLA" 120 $K --pair-impl xla
run "full, unrolled factorisations" 150 $K --unroll 8
for p in "${P[@]:1}"; do run "stages $p" 300 python3 -m sweeps.benchmark_stages --preset paper --primitives "$p" --reps 1; done
