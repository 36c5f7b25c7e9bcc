#!/usr/bin/env bash
# The datasets the carried-data GPU plans train on, made with the C engine on this machine's cores
# (data/ is ignored by git, so a fresh checkout has none of them):
#
#   bash benchmarks/gpu_data.sh grasp   # data/grasp_small.tar.xz for `gpu_plan.sh gn_carried`
#   bash benchmarks/gpu_data.sh push    # data/push_pack.tar.xz for `gpu_plan.sh dipn_carried`
#   bash benchmarks/gpu_data.sh all     # both, grasps first (the default)
#   bash benchmarks/gpu_data.sh push_big  # data/push_big.tar.xz: the push folders above and 163,840 more pushes
#                                         #   (4 per settled scene) for `gpu_plan.sh dipn_carried` with .whl_fit
#                                         #   PUSH_SEEDS="10 11 ... 17" PUSH_BIG=data/push_big2.tar.xz: more folders
#                                         #   PUSH_EXTRA="push_side_s20": folders under data/ made elsewhere, packed too
#   bash benchmarks/gpu_data.sh grasp_big  # data/grasp_big.tar.xz: the grasp folder above and GRASP_SEEDS
#                                          #   (default 8 9 10) more of 57,344 grasps each (4 per settled scene),
#                                          #   for `gpu_plan.sh gn_carried` with .whl_fit (restoring imports no MuJoCo)
#
# grasp: data/grasp_mixed_s7 (57,344 mixed-pool grasps, seed 7, 30 % packed scenes), stripped of
#   its images (python -m mjx_clutter.dataset_images strip) in 8 parts and packed: about 8.4 MB.
# grasp_big: data/grasp_mixed_s7 as above and data/grasp_mixed_p4_sN for each N of GRASP_SEEDS (--batch 64
#   --grasps-per-scene 4), each stripped in 8 parts (data/grasp_big/sN_p0 ... sN_p7), packed together.
# push: data/push (16,000 pushes, seed 0: the shipped DIPN's held-out folder), data/push_s3 and
#   data/push_s4 (16,384 each), packed together: about 10.4 MB.
# push_big: the push folders and data/push_p4_s10 ... s14 (32,768 pushes each, seeds 10-14, --batch 64
#   --pushes-per-scene 4: 36-52 samples/s on the 2-core CPU, 11-16 minutes a folder), packed together: 24.6 MB
#   for 213,888 pushes (the 4-per-scene folders compress to 2.8 MB each).
# An existing tar is kept; a folder is resumed by datagen itself (a complete one returns at once,
# one cut short goes on where it stopped, one made with other settings is refused).
# On the 2-core CPU (2026-12-21): grasps 1,116 s (51.5 samples/s), strip and pack 31 s; pushes
# 760 / 788 / 870 s (about 21 samples/s).
set -euo pipefail
cd "$(dirname "$0")/.."
what=${1:-all}
case "$what" in grasp|push|all|push_big|grasp_big) ;;
  *) echo "usage: bash benchmarks/gpu_data.sh [grasp|push|all|push_big|grasp_big]" >&2; exit 2;; esac
datagen() {  # datagen OUT KIND ARGS...: C-engine data into OUT (made, resumed, or already complete)
  local out=$1 kind=$2; shift 2
  echo "=== $out ($kind) $(date -u +%T)"; local t0=$SECONDS
  python3 -m mjx_clutter.datagen "$kind" --out "$out" --engine cpu --batch 32 --no-progress "$@" 2>&1 | grep -v -e '^WARNING: Nan' -e '^$'
  echo "=== $out: $((SECONDS - t0)) s"
}
base_push() {  # data/push (seed 0, the shipped DIPN's held-out folder), data/push_s3 and data/push_s4
  datagen data/push push --num-samples 16000 --shard-size 256
  for s in 3 4; do datagen "data/push_s$s" push --num-samples 16384 --shard-size 1024 --seed "$s"; done
}
strip_parts() {  # strip_parts SRC DST PREFIX: SRC without its images in 8 parts DST/PREFIX0 ... DST/PREFIX7
  local n per i
  n=$(python3 -c "import json; print(len(json.load(open('$1/manifest.json'))['shards']))")
  per=$(( (n + 7) / 8 ))
  for i in 0 1 2 3 4 5 6 7; do
    rm -rf "$2/$3$i"
    python3 -m mjx_clutter.dataset_images strip "$1" "$2/$3$i" --shards "$((i * per)):$(((i + 1) * per))"
  done
}
if [ "$what" = grasp_big ]; then
  if [ -f data/grasp_big.tar.xz ]; then echo "=== data/grasp_big.tar.xz: already there"; exit 0; fi
  datagen data/grasp_mixed_s7 grasp --num-samples 57344 --shard-size 1024 --pool mixed --seed 7 --packed-share 0.3
  mkdir -p data/grasp_big && strip_parts data/grasp_mixed_s7 data/grasp_big s7_p
  for s in ${GRASP_SEEDS:-8 9 10}; do
    python3 -m mjx_clutter.datagen grasp --out "data/grasp_mixed_p4_s$s" --engine cpu --batch 64 --grasps-per-scene 4 \
      --num-samples 57344 --shard-size 1024 --pool mixed --seed "$s" --packed-share 0.3 --no-progress 2>&1 \
      | grep -v -e '^WARNING: Nan' -e '^$'
    strip_parts "data/grasp_mixed_p4_s$s" data/grasp_big "s${s}_p"
  done
  tar -cJf data/grasp_big.tar.xz -C data/grasp_big . && ls -l data/grasp_big.tar.xz
  exit 0
fi
if [ "$what" = grasp ] || [ "$what" = all ]; then
  if [ -f data/grasp_small.tar.xz ]; then echo "=== data/grasp_small.tar.xz: already there"; else
    datagen data/grasp_mixed_s7 grasp --num-samples 57344 --shard-size 1024 --pool mixed --seed 7 --packed-share 0.3
    # in 8 parts (p0-p7, 7 shards each): gn_carried restores part after part while T_RESTORE lasts
    # and trains on the parts that came back whole, so a short restore still leaves data to train on
    rm -rf data/grasp_small && mkdir -p data/grasp_small && strip_parts data/grasp_mixed_s7 data/grasp_small p
    tar -cJf data/grasp_small.tar.xz -C data/grasp_small p0 p1 p2 p3 p4 p5 p6 p7 && ls -l data/grasp_small.tar.xz
  fi
fi
if [ "$what" != grasp ]; then
  if [ "$what" = push_big ]; then
    out=${PUSH_BIG:-data/push_big.tar.xz}
    if [ -f "$out" ]; then echo "=== $out: already there"; exit 0; fi
    base_push
    big=(push push_s3 push_s4)
    for s in ${PUSH_SEEDS:-10 11 12 13 14}; do
      python3 -m mjx_clutter.datagen push --out "data/push_p4_s$s" --engine cpu --batch 64 --pushes-per-scene 4 \
        --num-samples 32768 --shard-size 1024 --seed "$s" --no-progress 2>&1 | grep -v -e '^WARNING: Nan' -e '^$'
      big+=("push_p4_s$s")
    done
    for d in ${PUSH_EXTRA:-}; do  # folders under data/ made elsewhere, e.g. a GPU host's side push (push_side_s20)
      if [ -d "data/$d" ]; then big+=("$d"); else echo "=== PUSH_EXTRA: data/$d is not there, left out" >&2; fi
    done
    tar -cJf "$out" -C data "${big[@]}" && ls -l "$out"
    exit 0
  fi
  if [ -f data/push_pack.tar.xz ]; then echo "=== data/push_pack.tar.xz: already there"; else
    base_push
    tar -cJf data/push_pack.tar.xz -C data push push_s3 push_s4 && ls -l data/push_pack.tar.xz
  fi
fi
