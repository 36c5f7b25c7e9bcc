#!/usr/bin/env bash
# The datasets the carried-data GPU plans train on, made with the C engine on this machine's cores
# (data/ is ignored by git, so a fresh checkout has none of them):
#
#   bash benchmarks/gpu_data.sh grasp   # data/grasp_small.tar.xz for `gpu_plan.sh gn_carried`
#   bash benchmarks/gpu_data.sh push    # data/push_pack.tar.xz for `gpu_plan.sh dipn_carried`
#   bash benchmarks/gpu_data.sh all     # both, grasps first (the default)
#
# grasp: data/grasp_mixed_s7 (57,344 mixed-pool grasps, seed 7, 30 % packed scenes), stripped of
#   its images (python -m mjx_clutter.dataset_images strip) in 8 parts and packed: about 8.4 MB.
# push: data/push (16,000 pushes, seed 0: the shipped DIPN's held-out folder), data/push_s3 and
#   data/push_s4 (16,384 each), packed together: about 10.4 MB.
# An existing tar is kept; a folder is resumed by datagen itself (a complete one returns at once,
# one cut short goes on where it stopped, one made with other settings is refused).
# On the 2-core CPU (2026-12-21): grasps 1,116 s (51.5 samples/s), strip and pack 31 s; pushes
# 760 / 788 / 870 s (about 21 samples/s).
set -euo pipefail
cd "$(dirname "$0")/.."
what=${1:-all}
case "$what" in grasp|push|all) ;; *) echo "usage: bash benchmarks/gpu_data.sh [grasp|push|all]" >&2; exit 2;; esac
datagen() {  # datagen OUT KIND ARGS...: C-engine data into OUT (made, resumed, or already complete)
  local out=$1 kind=$2; shift 2
  echo "=== $out ($kind) $(date -u +%T)"; local t0=$SECONDS
  python3 -m mjx_clutter.datagen "$kind" --out "$out" --engine cpu --batch 32 --no-progress "$@" 2>&1 | grep -v -e '^WARNING: Nan' -e '^$'
  echo "=== $out: $((SECONDS - t0)) s"
}
if [ "$what" != push ]; then
  if [ -f data/grasp_small.tar.xz ]; then echo "=== data/grasp_small.tar.xz: already there"; else
    datagen data/grasp_mixed_s7 grasp --num-samples 57344 --shard-size 1024 --pool mixed --seed 7 --packed-share 0.3
    # in 8 parts (p0-p7, 7 shards each): gn_carried restores part after part while T_RESTORE lasts
    # and trains on the parts that came back whole, so a short restore still leaves data to train on
    rm -rf data/grasp_small && mkdir -p data/grasp_small
    n=$(python3 -c "import json; print(len(json.load(open('data/grasp_mixed_s7/manifest.json'))['shards']))")
    per=$(( (n + 7) / 8 ))
    for i in 0 1 2 3 4 5 6 7; do
      python3 -m mjx_clutter.dataset_images strip data/grasp_mixed_s7 "data/grasp_small/p$i" --shards "$((i * per)):$(((i + 1) * per))"
    done
    tar -cJf data/grasp_small.tar.xz -C data/grasp_small p0 p1 p2 p3 p4 p5 p6 p7 && ls -l data/grasp_small.tar.xz
  fi
fi
if [ "$what" != grasp ]; then
  if [ -f data/push_pack.tar.xz ]; then echo "=== data/push_pack.tar.xz: already there"; else
    datagen data/push push --num-samples 16000 --shard-size 256
    for s in 3 4; do datagen "data/push_s$s" push --num-samples 16384 --shard-size 1024 --seed "$s"; done
    tar -cJf data/push_pack.tar.xz -C data push push_s3 push_s4 && ls -l data/push_pack.tar.xz
  fi
fi
