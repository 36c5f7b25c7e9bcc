#!/usr/bin/env bash
# GPU training of the shippable DIPN and GN (presets dipn-gpu, gn-gpu, dipn-cpu, gn-cpu) on MJX
# data, each stage under its own time limit; the best checkpoint of each run is exported to
# $OUT/weights-<preset>.tar (a nets.checkpoint folder) and its metrics to $OUT/<preset>.jsonl.
#
#   PRESETS="dipn-gpu:4000:300 gn-gpu:2000:200" bash benchmarks/gpu_train.sh
#   ENGINE=cpu T_PUSH=0 T_GRASP=240 PRESETS="gn-cpu:4000:300:32" bash benchmarks/gpu_train.sh   # GN on C-engine data
#   ENGINE=cpu PUSH_DIR=data/push_gpu PUSH_EVAL_DIR=data/push PRESETS="dipn-cpu:8000:90:64" bash benchmarks/gpu_train.sh
#     (DIPN on new pushes made there, evaluated on a dataset it never trained on; PUSH_SEED=1 keeps
#     them apart from the seed-0 data/push)
#   TRAIN_ARGS="--data.mirror-augment" ...: extra train.py flags for every preset
#   GRASP_POOL=mixed: GN data on every VFT and DIPN object (default vft-10); PUSH_POOL likewise
#   GRASP_ARGS="--packed-share 0.3": extra datagen grasp flags
#   ARGS_gn_gpu="--train.init-from nets/weights/gn_gpu --train.lr 5e-5": extra flags for one preset
#     (ARGS_ + the preset's name with - as _), after TRAIN_ARGS
STAGE_TAIL=12
source "$(dirname "$0")/gpu_common.sh"
mkdir -p "$OUT/weights"

# ENGINE=cpu makes the data with the C engine on the machine's cores (faster than MJX so far,
# docs/benchmarks.md); a datagen stage cut by its limit leaves a resumable dataset of whole shards.
ENGINE=${ENGINE:-mjx}
PUSH_DIR=${PUSH_DIR:-data/push}; GRASP_DIR=${GRASP_DIR:-data/grasp}
if [ "$ENGINE" = cpu ]; then PB=256; PS=1024; GB=256; GS=1024; else PB=4096; PS=8192; GB=2048; GS=4096; fi
if [ -z "${SKIP_DATAGEN:-}" ]; then  # SKIP_DATAGEN=1: train on $PUSH_DIR, $GRASP_DIR as they are
  stage datagen_push "${T_PUSH:-90}" python3 -m mjx_clutter.datagen push --out "$PUSH_DIR" --engine "$ENGINE" \
    --num-samples "${PUSH_SAMPLES:-131072}" --seed "${PUSH_SEED:-0}" --pool "${PUSH_POOL:-vft-10}" --batch $PB --shard-size $PS --no-progress
  stage datagen_grasp "${T_GRASP:-70}" python3 -m mjx_clutter.datagen grasp --out "$GRASP_DIR" --engine "$ENGINE" \
    --num-samples "${GRASP_SAMPLES:-32768}" --seed "${GRASP_SEED:-0}" --pool "${GRASP_POOL:-vft-10}" --batch $GB --shard-size $GS --no-progress ${GRASP_ARGS:-}
fi
# PRESETS: "name:steps:seconds[:batch] ..."; the -cpu presets are the small nets the CPU demo uses
for spec in ${PRESETS:-dipn-gpu:2000:150 gn-gpu:1000:150 dipn-cpu:3000:60:64 gn-cpu:1000:60:32}; do
  IFS=: read -r preset steps limit batch <<< "$spec"
  evalargs=()
  if [ "${preset%%-*}" = dipn ]; then
    data=$PUSH_DIR; [ -n "${PUSH_EVAL_DIR:-}" ] && evalargs=(--data.eval-folder "$PUSH_EVAL_DIR")
  else
    data=$GRASP_DIR
  fi
  run=runs/gpu-$preset
  own="ARGS_${preset//-/_}"
  stage "train_$preset" "$limit" python3 train.py --preset "$preset" --name "gpu-$preset" --data.folder "$data" "${evalargs[@]}" \
    --train.steps "$steps" ${batch:+--train.batch-size "$batch"} --no-progress --no-tensorboard ${TRAIN_ARGS:-} ${!own:-}
  rc=$?
  cp "$run/metrics.jsonl" "$OUT/$preset.jsonl" 2>/dev/null
  if [ $rc -eq 0 ] || [ $rc -eq 124 ]; then  # finished, or stopped by its time limit: export the best checkpoint
    python3 -c "from nets.training import export_run; print(export_run('$run', '$OUT/weights/$preset'))" 2>&1 | tail -n 2
    # a checkpoint folder is too deep to come back through $OUT: one tar per preset
    [ -d "$OUT/weights/$preset" ] && tar -C "$OUT/weights" -cf "$OUT/weights-$preset.tar" "$preset" &&
      rm -rf "${OUT:?}/weights/$preset"
  fi
done
echo "=== done $(date -u +%T)"
