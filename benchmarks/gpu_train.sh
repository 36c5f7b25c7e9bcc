#!/usr/bin/env bash
# GPU training of the shippable DIPN and GN (presets dipn-gpu, gn-gpu) on freshly generated MJX
# data, each stage under its own time limit; the best checkpoint of each run is exported to
# $OUT/weights/{dipn,gn} and its metrics to $OUT/<run>.jsonl.
#
#   DIPN_STEPS=4000 GN_STEPS=2000 bash benchmarks/gpu_train.sh
set -u
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT/weights"
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache}
export JAX_PLATFORMS=${JAX_PLATFORMS:-cuda,cpu}

stage() {  # stage NAME SECONDS CMD...
  local name=$1 limit=$2; shift 2
  echo "=== $name (limit ${limit}s) $(date -u +%T)"
  local t0=$SECONDS
  timeout "$limit" "$@" > "$OUT/$name.txt" 2>&1
  local rc=$?
  tail -n 12 "$OUT/$name.txt"
  echo "=== $name rc=$rc in $((SECONDS - t0))s"
}

stage datagen_push "${T_PUSH:-90}" python3 -m mjx_clutter.datagen push --out data/push \
  --num-samples "${PUSH_SAMPLES:-131072}" --batch 4096 --shard-size 8192 --no-progress
stage datagen_grasp "${T_GRASP:-70}" python3 -m mjx_clutter.datagen grasp --out data/grasp \
  --num-samples "${GRASP_SAMPLES:-32768}" --batch 2048 --shard-size 4096 --no-progress
for net in dipn gn; do
  steps_var=${net^^}_STEPS; t_var=T_${net^^}
  stage "train_$net" "${!t_var:-180}" python3 train.py --preset "$net-gpu" --name "$net-gpu" \
    --train.steps "${!steps_var:-2000}" --no-progress --no-tensorboard
  cp "runs/$net-gpu/metrics.jsonl" "$OUT/$net-gpu.jsonl" 2>/dev/null
  python3 -c "from nets.training import export_run; print(export_run('runs/$net-gpu', '$OUT/weights/$net'))" \
    2>&1 | tail -n 2
done
echo "=== done $(date -u +%T)"
