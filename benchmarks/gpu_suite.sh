#!/usr/bin/env bash
# The GPU benchmark suite: physics, data generation (MJX and the C engine on all cores), nets,
# training steps and search, each under its own time limit, results under $OUT (default runs/gpu).
#
#   bash benchmarks/gpu_suite.sh            # on a GPU node, after `pip install -e .`
#
# Stages that run out of time leave what they printed in $OUT/<stage>.txt; the rest still run.
# Every stage is compile-bound at first (one H200: 80-120 s to settle 8,192 scenes, 101 s to
# compile the push), so the default limits fit one stage per 10-minute call:
#   ONLY=physics bash benchmarks/gpu_suite.sh;  ONLY=datagen_push_mjx,nets bash benchmarks/gpu_suite.sh
# Datasets land in data/push and data/grasp (kept for training).
source "$(dirname "$0")/gpu_common.sh"
PUSH_SAMPLES=${PUSH_SAMPLES:-65536}
GRASP_SAMPLES=${GRASP_SAMPLES:-16384}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"; nproc
python3 -c "import jax, mujoco; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__)"

stage physics "${T_PHYSICS:-480}" python3 -m mjx_clutter.bench --batch-sizes ${PHYSICS_BATCHES:-1024 8192} --cpu-batch 1024 \
  --out "$OUT/bench_physics.json"
stage profile "${T_PROFILE:-300}" python3 benchmarks/profile_step.py --batch 8192 --scenes 256 --steps 20 \
  --variants base cg16 cg32 --no-groups --json "$OUT/profile.json"
stage datagen_push_mjx "${T_PUSH:-420}" python3 -m mjx_clutter.datagen push --out data/push \
  --num-samples "$PUSH_SAMPLES" --batch 4096 --shard-size 8192 --no-progress
cp data/push/manifest.json "$OUT/push_manifest.json" 2>/dev/null
ls -l --time-style=+%s.%N data/push > "$OUT/push_shard_times.txt" 2>/dev/null  # steady-state rate from shard times
stage datagen_push_cpu "${T_PUSH_CPU:-120}" python3 -m mjx_clutter.datagen push --out /tmp/push_cpu \
  --num-samples 2048 --batch 512 --shard-size 1024 --engine cpu --no-progress
cp /tmp/push_cpu/manifest.json "$OUT/push_cpu_manifest.json" 2>/dev/null
stage datagen_grasp_mjx "${T_GRASP:-420}" python3 -m mjx_clutter.datagen grasp --out data/grasp \
  --num-samples "$GRASP_SAMPLES" --batch 2048 --shard-size 4096 --no-progress
cp data/grasp/manifest.json "$OUT/grasp_manifest.json" 2>/dev/null
stage nets "${T_NETS:-240}" python3 benchmarks/bench_nets.py --json "$OUT/bench_nets.json"
stage train "${T_TRAIN:-300}" python3 benchmarks/bench_train.py --preset-dipn dipn-paper --preset-gn gn-paper \
  --json "$OUT/bench_train.json"
stage search "${T_SEARCH:-300}" python3 benchmarks/bench_search.py --real-nets --json "$OUT/bench_search.json"
# The VFT budget (150 iterations, K = 64) with real nets, scoring only what the search reads.
SEARCH_REAL="benchmarks/bench_search.py --batch-sizes --real-nets --real-iterations 150 --score-children visited"
stage search_real "${T_SEARCH_REAL:-170}" python3 $SEARCH_REAL --rollout-candidates 0 8 --real-batch-sizes 1 16 \
  --json "$OUT/bench_search_real.json"
stage search_bf16 "${T_SEARCH_BF16:-80}" python3 $SEARCH_REAL --dtype bfloat16 --rollout-candidates 8 \
  --json "$OUT/bench_search_bf16.json"
stage search_shipped "${T_SEARCH_SHIPPED:-70}" python3 $SEARCH_REAL --gn-preset shipped --rollout-candidates 8 \
  --real-batch-sizes 1 256 --json "$OUT/bench_search_shipped.json"
stage nets_bf16 "${T_NETS_BF16:-150}" python3 benchmarks/bench_nets.py --dtype bfloat16 --gn-batch 16,64 --json "$OUT/bench_nets_bf16.json"
stage search_stub "${T_SEARCH_STUB:-40}" python3 benchmarks/bench_search.py --batch-sizes 1 256 --iterations 150 \
  --repeats 2 --json "$OUT/bench_search_stub.json"
echo "=== done $(date -u +%T)"
