#!/usr/bin/env bash
# The paper preset on the GPU machine in one call: the sweep (training, evaluation,
# the learned skill graph) with the later programs compiled in the background.
# Writes gpu.txt, paper.log (each line prefixed by the seconds since the start),
# results.json, table.md, fig4.png, graph.png and graph.gif into OUTDIR.
# Usage: bash benchmarks/gpu_paper.sh OUTDIR [SECONDS] [extra softpeg sweep flags]
# SOFTPEG_RUN_DIR=DIR puts the run folder there (e.g. under OUTDIR, so that an
# unfinished run comes back and can be resumed in a later call).
set -u
out=${1:?usage: gpu_paper.sh OUTDIR [SECONDS] [flags]}
budget=${2:-540}
shift 2 || shift $#
mkdir -p "$out"
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$out/gpu.txt" 2>&1
python3 -c "import jax, sys; print('jax', jax.__version__, jax.devices(), 'python', sys.version.split()[0])" >> "$out/gpu.txt" 2>&1
tag=$(printf %s "$*" | tr -c "A-Za-z0-9" "_")
run=${SOFTPEG_RUN_DIR:-/tmp/runs/paper${tag:+_$tag}}
resume=""
[ -f "$run/config.json" ] && resume="--resume"
start=$(date +%s)
timeout "$budget" python3 -m softpeg_jax sweep --preset paper --out "$run" --single-device --precompile $resume "$@" 2>&1 \
  | grep --line-buffered -v -i -E "warp|delay kernel" \
  | while IFS= read -r line; do printf '%4ds %s\n' "$(( $(date +%s) - start ))" "$line"; done >> "$out/paper.log"
echo "sweep rc=${PIPESTATUS[0]} wall=$(( $(date +%s) - start ))s $resume $*" >> "$out/paper.log"
for f in config.json results.json table.md fig4.png graph.png graph.gif; do cp "$run/$f" "$out/" 2>/dev/null; done
exit 0
