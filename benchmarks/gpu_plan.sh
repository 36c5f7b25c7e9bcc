#!/usr/bin/env bash
# The GPU work still owed, as plans of one 10-minute call each (results under $OUT):
#
#   bash benchmarks/gpu_plan.sh gn        # GN data + GPU benches, then GN training (two sizes at once)
#   bash benchmarks/gpu_plan.sh dipn      # push data from the C engine and from MJX at once, then DIPN training
#                                         #   (T_TRAIN=0 T_DATA=520: the end-to-end datagen comparison alone, #3;
#                                         #   MJX's push compiles for about 4 minutes on an H100 first)
#   bash benchmarks/gpu_plan.sh physics   # the physics benchmark, then the VFT-budget search rows
#   bash benchmarks/gpu_plan.sh nets      # GN gripper convs as matmul vs direct; VFT search for 1 and 256 episodes
#   bash benchmarks/gpu_plan.sh combo     # C-engine push data while the GPU times GN (matmul vs conv) and the
#                                         #   256-episode search (and, with T_PROFILE, the 64- vs 96-slot
#                                         #   MJX step); then DIPN training on that data (one call)
#   bash benchmarks/gpu_plan.sh dipn_carried  # DIPN training alone on carried pushes (data/push + EXTRA_PUSH)
#   bash benchmarks/gpu_plan.sh gn_carried  # both GNs on carried grasps without images, restored on the GPU
#   bash benchmarks/gpu_plan.sh owed      # the benches the open issues wait on (render, GN convs, 256-episode
#                                         #   search, 64- vs 96-slot step), then VFT on VFT simple (~8 min)
#   bash benchmarks/gpu_plan.sh decisions # one episode's whole VFT decision with and without batched scores,
#                                         #   then the model calls and whole decisions at 64 and 128 episodes (#5);
#                                         #   the *_WIN stages: the children scored by the GN on a window (GN_WIN)
#   bash benchmarks/gpu_plan.sh table     # evaluate.py rows with the shipped weights: VFT and one-step on VFT
#                                         #   simple, DIPN+GN on DIPN hard (shipped GN, then gn_gpu), one-step
#                                         #   on VFT hard (30 runs each);
#                                         #   needs the scene files: cp -r ../shared/benchmarks .bench, carry .bench,
#                                         #   MJX_CLUTTER_BENCHMARKS=$PWD/.bench
#
# While the C engine makes data on cores 4-15 (JAX on the CPU there), the GPU jobs run on cores
# 0-3, so neither waits on the other. Two trainings share the GPU, each limited to 45 % of its
# memory. Every stage keeps its own time limit (gpu_common.sh); a cut datagen stage leaves whole
# shards, a cut training still exports its best checkpoint as $OUT/weights-<preset>.tar.
# The CPU (C engine) rates measured here are on 12 of the 16 cores, beside GPU work.
# At the end everything in $OUT but the weight tars goes into $OUT/logs.tar: a device call
# brings back at most 8 files of at most 16 MiB (tar -xf logs.tar where they land; a weight tar
# over 15 MiB comes in parts: cat weights-P.tar.part* > weights-P.tar).
here=$(dirname "$0")
source "$here/gpu_common.sh"; export OUT
data_cores=${DATA_CORES:-4-15}; gpu_cores=${GPU_CORES:-0-3}
CB=${C_BATCH:-256}; CS=${C_SHARD:-1024}  # C-engine batch and shard size (MJX: 4096 / 8192)
shards() { ls -l --time-style=+%s.%N "$1" > "$OUT/$(basename "$1")_shards.txt" 2>/dev/null
           cp "$1/manifest.json" "$OUT/$(basename "$1")_manifest.json" 2>/dev/null; }
has_shards() { python3 -c "import json,sys; sys.exit(0 if json.load(open('$1/manifest.json'))['shards'] else 1)" 2>/dev/null; }
# bring_data DIR: with BRING_DATA=1, the folder's whole shards come back as $OUT/data-NAME.tar.xz (a cut job's
# folder resumes where it stopped: unpack into data/ and run the same datagen command)
bring_data() { [ "${BRING_DATA:-0}" = 1 ] && has_shards "$1" &&
  XZ_OPT=-T0 tar -cJf "$OUT/data-$(basename "$1").tar.xz" -C "$(dirname "$1")" "$(basename "$1")" || true; }
pack_out() {  # all but weights-*.tar and data-*.tar.xz into logs.tar; those over 15 MiB in 15 MiB parts
  (cd "$OUT" && files=$(ls | grep -v -e '^weights-.*\.tar$' -e '^data-.*\.tar\.xz$' -e '^logs\.tar$') &&
   [ -n "$files" ] && tar -cf logs.tar $files && rm -rf $files)
  for t in "$OUT"/weights-*.tar "$OUT"/data-*.tar.xz; do  # a file over 16 MiB does not come back: cat NAME.part* > NAME
    [ -f "$t" ] && [ "$(stat -c %s "$t")" -gt 15728640 ] && split -b 15M -d "$t" "$t.part" && rm "$t"
  done
  ls -l "$OUT"
}
trap pack_out EXIT
# EXTRA_PUSH: carried push folders (space-separated, e.g. made on the 2-core CPU beforehand) the DIPNs
# train on as well; a folder without shards is left out with a line saying so
extra_push() {
  local ok=() d
  for d in ${EXTRA_PUSH:-}; do
    if has_shards "$d"; then ok+=("$d"); else echo "=== EXTRA_PUSH: $d has no shards, left out" >&2; fi
  done
  [ ${#ok[@]} -gt 0 ] && echo "--data.extra-folders ${ok[*]}"
}
# eval_stage NAME SECONDS DIR ARGS...: evaluate.py (C engine physics, no pictures) writing $OUT/DIR. With
# PRIOR set to a carried folder of an earlier call's results (its logs.tar unpacked), a DIR found
# there is copied in and resumed: a row finished before is not run again, a row cut by its time
# limit runs only its episodes left running (evaluate.py --resume).
eval_stage() {
  local name=$1 limit=$2 dir=$3; shift 3
  local resume=""
  if [ -f "${PRIOR:-/nonexistent}/$dir/results.json" ]; then cp -r "$PRIOR/$dir" "$OUT/$dir"; resume=--resume; fi
  stage "$name" "$limit" python3 evaluate.py --engine cpu --no-videos --no-strips --out "$OUT/$dir" $resume "$@" ${EVAL_ARGS:-}
}
# the physics benchmark at the size of the H200 row in docs/benchmarks.md (MJX 8,192 pushes, C engine 1,024)
PB="-m mjx_clutter.bench --batch-sizes 8192 --cpu-batch 1024 --repeats 1"
# the GN map with its gripper convs as one matrix product and computed directly (64 heightmaps, 16 rotations)
GB="benchmarks/bench_nets.py --gripper-impl matmul conv --skip-dipn --skip-imagine --gn-batch 64 --repeats 5"
# the VFT search at VFT's budget with real nets (150 iterations, K = 64, depth 4)
SR="benchmarks/bench_search.py --batch-sizes --real-nets --real-iterations 150 --score-children visited --rollout-candidates 8"

two_trainings() {  # $1, $2: PRESETS specs, trained at once on the GPU
  (XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 PRESETS="$1" bash "$here/gpu_train.sh" > "$OUT/train_a.log" 2>&1) &
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 PRESETS="$2" bash "$here/gpu_train.sh" > "$OUT/train_b.log" 2>&1
  wait; cat "$OUT/train_a.log" "$OUT/train_b.log"
}

# SIDE_PUSH=SECONDS: push data from the C engine on the data cores while any plan runs (pinned to the GPU
# cores then): data/push_side (SIDE_SEED, default 20; 4 pushes per settled scene), brought back with BRING_DATA=1
side_push() {
  stage side_push "$SIDE_PUSH" env JAX_PLATFORMS=cpu taskset -c "$data_cores" python3 -m mjx_clutter.datagen push \
    --out data/push_side --engine cpu --seed "${SIDE_SEED:-20}" --num-samples 262144 --batch "${SIDE_BATCH:-128}" \
    --shard-size 1024 --pushes-per-scene 4 --no-progress > "$OUT/side_push.log" 2>&1
  shards data/push_side; bring_data data/push_side
}
side_pid=""
if [ "${SIDE_PUSH:-0}" -gt 0 ]; then side_push & side_pid=$!; taskset -cp "$gpu_cores" $$ > /dev/null; fi

case "${1:-}" in
  gn)
    (stage data_grasp "${T_DATA:-245}" env JAX_PLATFORMS=cpu taskset -c "$data_cores" python3 -m mjx_clutter.datagen grasp \
      --out data/grasp_mixed --engine cpu --pool mixed --packed-share 0.3 --num-samples 65536 --batch "$CB" \
      --shard-size "$CS" --no-progress > "$OUT/data_grasp.log" 2>&1; shards data/grasp_mixed) &
    taskset -c "$gpu_cores" env ONLY=nets_bf16,search_shipped,search_bf16 bash "$here/gpu_suite.sh"
    wait; cat "$OUT/data_grasp.log"
    has_shards data/grasp_mixed || { echo "no grasp shards: no training"; exit 1; }
    export ENGINE=cpu SKIP_DATAGEN=1 GRASP_DIR=data/grasp_mixed TRAIN_ARGS="--loss.gn-map-weight 1.0"
    two_trainings "gn-cpu:6000:${T_TRAIN:-200}:32" "gn-gpu:6000:${T_TRAIN:-200}"
    ;;
  dipn)
    (stage data_push_c "${T_DATA:-300}" env JAX_PLATFORMS=cpu taskset -c "$data_cores" python3 -m mjx_clutter.datagen push \
      --out data/push_c --engine cpu --pool vft-10 --seed 1 --num-samples 131072 --batch "$CB" --shard-size "$CS" --no-progress \
      --pushes-per-scene "${PPS:-1}" > "$OUT/data_push_c.log" 2>&1; shards data/push_c) &
    stage data_push_mjx "${T_DATA:-300}" taskset -c "$gpu_cores" python3 -m mjx_clutter.datagen push --out data/push_mjx \
      --engine mjx --pool vft-10 --seed 2 --num-samples 131072 --batch "${MJX_BATCH:-4096}" --shard-size "${MJX_SHARD:-8192}" \
      --pushes-per-scene "${PPS:-1}" --no-progress > "$OUT/data_push_mjx.log" 2>&1; shards data/push_mjx
    wait; cat "$OUT/data_push_c.log" "$OUT/data_push_mjx.log"
    bring_data data/push_c; bring_data data/push_mjx
    has_shards data/push_c || { echo "no C-engine push shards: no training"; exit 1; }
    extra=""; has_shards data/push_mjx && extra="--data.extra-folders data/push_mjx"
    # evaluated on data/push (16,000 CPU pushes, seed 0) where it was carried; else on its own held-out share
    [ -f data/push/manifest.json ] && export PUSH_EVAL_DIR=data/push
    export ENGINE=cpu SKIP_DATAGEN=1 PUSH_DIR=data/push_c TRAIN_ARGS="--data.mirror-augment $extra"
    two_trainings "dipn-cpu:20000:${T_TRAIN:-230}:64" "dipn-gpu:12000:${T_TRAIN:-230}"
    ;;
  physics)
    timeout "${T_PHYSICS:-380}" python3 $PB --out "$OUT/bench_physics.json" \
      > "$OUT/physics.txt" 2>&1; tail -n 30 "$OUT/physics.txt"
    ONLY=search_real bash "$here/gpu_suite.sh"
    ;;
  nets)
    stage nets_gripper "${T_NETS:-140}" python3 benchmarks/bench_nets.py --gripper-impl matmul conv --k 64,256 --gn-batch 16,64 \
      --json "$OUT/bench_nets_gripper.json"
    stage nets_gripper_bf16 "${T_NETS_BF16:-80}" python3 benchmarks/bench_nets.py --dtype bfloat16 --gripper-impl matmul conv \
      --k 256 --gn-batch 64 --skip-imagine --json "$OUT/bench_nets_gripper_bf16.json"
    stage search_256 "${T_SEARCH_256:-290}" python3 $SR --gn-preset shipped --candidate-batch 4 --gn-rotation-batch 2 \
      --real-batch-sizes 1 128 256 --json "$OUT/bench_search_256.json"
    stage search_default "${T_SEARCH_DEFAULT:-0}" python3 $SR --real-batch-sizes 1 --json "$OUT/bench_search_default.json"
    ;;
  combo)
    (stage data_push_c "${T_DATA:-230}" env JAX_PLATFORMS=cpu taskset -c "$data_cores" python3 -m mjx_clutter.datagen push \
      --out data/push_c --engine cpu --pool vft-10 --seed 1 --num-samples 131072 --batch "$CB" --shard-size "$CS" --no-progress \
      > "$OUT/data_push_c.log" 2>&1; shards data/push_c) &
    taskset -c "$gpu_cores" bash -c "source $here/gpu_common.sh
      stage render ${T_RENDER:-40} python3 benchmarks/bench_render.py --batch-sizes 64 1024 --json $OUT/bench_render.json
      stage nets_gripper ${T_NETS:-70} python3 $GB --json $OUT/bench_nets_gripper.json
      stage nets_bf16 ${T_NETS_BF16:-0} python3 benchmarks/bench_nets.py --dtype bfloat16 --k 256,1024 --gn-batch 64 \
        --skip-imagine --repeats 5 --json $OUT/bench_nets_bf16.json
      stage search_256 ${T_SEARCH_256:-150} python3 $SR --gn-preset shipped --candidate-batch 4 --gn-rotation-batch 2 \
        --real-batch-sizes 256 --real-repeats 0 --json $OUT/bench_search_256.json
      stage profile_contacts ${T_PROFILE:-0} python3 benchmarks/profile_step.py --batch 8192 --variants base contacts96 \
        --no-groups --json $OUT/profile_contacts.json"
    wait; cat "$OUT/data_push_c.log"
    has_shards data/push_c || { echo "no C-engine push shards: no training"; exit 1; }
    export ENGINE=cpu SKIP_DATAGEN=1 PUSH_DIR=data/push_c TRAIN_ARGS="--data.mirror-augment $(extra_push)"
    two_trainings "dipn-cpu:20000:${T_TRAIN:-200}:64" "dipn-gpu:12000:${T_TRAIN:-200}"
    ;;
  dipn_carried)  # DIPN training on carried pushes only (no data made there): CARRIED_PUSH (default data/push,
                 # held out as for the shipped DIPN) plus EXTRA_PUSH; carry .whl_train and those folders (the
                 # working tree, the wheels and the data must fit in 64 MiB together: one 16,000-push folder
                 # fits). PUSH_TAR: a .tar.xz of push folders (tar -cJf P.tar.xz -C data push push_s3 ...,
                 # about 3.5 MB per 16,384 pushes) unpacked into data/ first; EXTRA_PUSH then defaults to
                 # every unpacked folder but CARRIED_PUSH. Carry .whl_fit (no simulator) with GPU_NEEDS=fit to
                 # leave ~48 MB to the data; ARGS_dipn_cpu="--train.init-from nets/weights/dipn_cpu ..." fine-tunes
    carried=${CARRIED_PUSH:-data/push}
    if [ -n "${PUSH_TAR:-}" ]; then
      members=$(tar -xvJf "$PUSH_TAR" -C data) || { echo "PUSH_TAR $PUSH_TAR: could not unpack"; exit 1; }
      if [ -z "${EXTRA_PUSH:-}" ]; then
        EXTRA_PUSH=$(cut -d/ -f1 <<< "$members" | sort -u | sed 's|^|data/|' | grep -vx "$carried" | tr '\n' ' ')
      fi
      echo "=== PUSH_TAR: held out from $carried; also training on: $EXTRA_PUSH"
    fi
    # DIPN_MIRROR=1 adds mirrored pushes (they cost the small net 2.5 points from scratch: docs/model_card.md);
    # every folder keeps the 10 % held out that the shipped DIPN is scored on (dipn-gpu's preset holds out 2 %)
    mirror=""; [ "${DIPN_MIRROR:-0}" = 1 ] && mirror=--data.mirror-augment
    export ENGINE=cpu SKIP_DATAGEN=1 PUSH_DIR=$carried TRAIN_ARGS="--data.holdout-fraction 0.1 $mirror $(extra_push)"
    spec_cpu="dipn-cpu:${DIPN_CPU_STEPS:-20000}:${T_TRAIN:-300}:64"; spec_gpu="dipn-gpu:${DIPN_GPU_STEPS:-12000}:${T_TRAIN:-300}"
    # DIPN_ONLY=dipn-gpu (or dipn-cpu): that preset alone, with the whole GPU
    case "${DIPN_ONLY:-}" in
      "") two_trainings "$spec_cpu" "$spec_gpu" ;;
      dipn-gpu|dipn-cpu) if [ "$DIPN_ONLY" = dipn-gpu ]; then spec=$spec_gpu; else spec=$spec_cpu; fi
        PRESETS="$spec" bash "$here/gpu_train.sh" > "$OUT/train_a.log" 2>&1; cat "$OUT/train_a.log" ;;
      *) echo "DIPN_ONLY must be dipn-gpu or dipn-cpu, got $DIPN_ONLY" >&2; exit 2 ;;
    esac
    # then, T_DEC1 s each (0 = skip), one episode's decision at VFT's budget with the shipped nets, its scores
    # one call per state and batched per iteration (SearchConfig.batch_scores; needs no simulator either)
    for bs in no-batch-scores batch-scores; do
      stage "decision_1_$bs" "${T_DEC1:-0}" python3 benchmarks/profile_search.py --batch-sizes 1 --no-pieces --decision \
        "--$bs" --json "$OUT/decision_1_$bs.json"
    done
    ;;
  gn_carried)  # GN training on grasps made beforehand (e.g. on the 2-core CPU) and carried without their
               # images: CARRIED_GRASP, a .tar.xz of folders made by `python -m mjx_clutter.dataset_images
               # strip SRC DST --shards A:B` (about 0.15 KB a grasp after xz), restored here on the GPU in
               # turn while T_RESTORE (s, all parts together) lasts; both GNs train on every folder that
               # came back whole, fine-tuned from the shipped weights (ARGS_gn_gpu, ARGS_gn_cpu: see gpu_train.sh).
               # Restoring and training import no MuJoCo: carry .whl_fit with GPU_NEEDS=fit, which leaves about
               # 40 MiB to the grasps (data/grasp_big.tar.xz of `gpu_data.sh grasp_big`: 229,376 grasps in 32
               # parts; .whl and .whl_train leave 8 MiB or less)
    mkdir -p data/carried && tar -xJf "${CARRIED_GRASP:-data/grasp_small.tar.xz}" -C data/carried || exit 1
    # every part in one program (one renderer compile), stopping between shards after T_RESTORE s
    t=${T_RESTORE:-150}
    stage restore $((t + 60)) python3 -m mjx_clutter.dataset_images restore-parts data/carried/*/ --into data/grasp_ \
      --seconds "$t" --batch "${RESTORE_BATCH:-1024}" --no-progress --list "$OUT/restored.txt"
    mapfile -t restored < <(cat "$OUT/restored.txt" 2>/dev/null)
    [ ${#restored[@]} -gt 0 ] || { echo "no grasp folder restored: no training"; exit 1; }
    extra=""; [ ${#restored[@]} -gt 1 ] && extra="--data.extra-folders ${restored[*]:1}"
    export ENGINE=cpu SKIP_DATAGEN=1 GRASP_DIR=${restored[0]} TRAIN_ARGS="--loss.gn-map-weight 1.0 $extra"
    export ARGS_gn_gpu=${ARGS_gn_gpu---train.init-from nets/weights/gn_gpu --train.lr 5e-5 --train.warmup-steps 50}
    export ARGS_gn_cpu=${ARGS_gn_cpu---train.init-from nets/weights/gn_cpu --train.lr 3e-4 --train.warmup-steps 20}
    two_trainings "gn-gpu:${GN_STEPS:-5000}:${T_TRAIN:-330}" "gn-cpu:${GN_CPU_STEPS:-12000}:${T_TRAIN:-330}:32"
    ;;
  owed)  # the GPU numbers the open issues still wait on, shortest first, then the headline task row:
         # renderer (#2), GN gripper convs in f32 and bf16 and at the shipped GN size (#4, #5), DIPN in bf16 at K 256 and 1024 on 4 scenes (#4),
         # 256-episode search (#5), 64- vs 96-slot step (#2), with T_PHYSICS the push bench (#2),
         # VFT on VFT simple with the shipped nets (#6; needs .bench as for table; a cut run writes
         # the episodes that had ended, and PRIOR (eval_stage above) finishes it in a later call)
    # render, nets_gripper(_bf16), nets_dipn_bf16 and physics ran on one H100 on 2026-12-21 (docs/benchmarks.md):
    # off by default since; T_RENDER=40 T_NETS=60 T_NETS_BF16=60 T_DIPN=45 T_PHYSICS=420 run them again
    stage render "${T_RENDER:-0}" python3 benchmarks/bench_render.py --batch-sizes 64 1024 --json "$OUT/bench_render.json"
    stage nets_gripper "${T_NETS:-0}" python3 $GB --json "$OUT/bench_nets_gripper.json"
    stage nets_gripper_bf16 "${T_NETS_BF16:-0}" python3 $GB --dtype bfloat16 --json "$OUT/bench_nets_gripper_bf16.json"
    # the shipped GN's size (gn_cpu, 5 x 15 gripper kernels): its Toeplitz products do 3.6x the FLOPs of its
    # direct convs (benchmarks/cost_search.py), so which is faster on a GPU at this size is not the default GN's answer
    # (ran on one H200, 2026-12-21 evening: T_NETS_CPU=60 runs it again)
    stage nets_gripper_cpu "${T_NETS_CPU:-0}" python3 $GB --gn-config cpu --json "$OUT/bench_nets_gripper_cpu.json"
    stage nets_dipn_bf16 "${T_DIPN:-0}" python3 benchmarks/bench_nets.py --dtype bfloat16 --k 256,1024 --scenes 4 \
      --skip-gn --skip-imagine --repeats 5 --json "$OUT/bench_nets_dipn_bf16.json"
    # DIPN training rates of both shippable sizes (synthetic batches through the real render + loss + step), to size
    # the steps of a dipn_carried call to its time limit (ran on one H200, 2026-12-21 late: T_TRAIN_BENCH=50 again)
    for spec in dipn-gpu:float32 dipn-gpu:bfloat16 dipn-cpu:float32; do
      stage "train_bench_${spec/:/_}" "${T_TRAIN_BENCH:-0}" python3 benchmarks/bench_train.py --nets dipn \
        --preset-dipn "${spec%%:*}" --dtype "${spec##*:}" --pool vft-10 --batch-size 64 --chunk-steps 25 --chunks 3 \
        --json "$OUT/bench_train_${spec/:/_}.json"
    done
    # where a batched decision's time goes: each model call and its pieces timed alone at 256 episodes, then at 16
    # with one whole decision beside them (benchmarks/profile_search.py; about 2 minutes each on a GPU, not run yet)
    # one episode: all K children and all 16 rotations in one pass each, then chunked as for 256 episodes
    stage profile_search_1 "${T_PROF_SEARCH_1:-100}" python3 benchmarks/profile_search.py --batch-sizes 1 \
      --decision --json "$OUT/profile_search_1.json"
    stage profile_search_1_chunked "${T_PROF_SEARCH_1C:-100}" python3 benchmarks/profile_search.py --batch-sizes 1 \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --json "$OUT/profile_search_1_chunked.json"
    stage profile_search_256 "${T_PROF_SEARCH:-200}" python3 benchmarks/profile_search.py --batch-sizes 256 \
      --candidate-batch 4 --gn-rotation-batch 2 --json "$OUT/profile_search_256.json"
    stage profile_search_16 "${T_PROF_SEARCH_16:-0}" python3 benchmarks/profile_search.py --batch-sizes 16 \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --json "$OUT/profile_search_16.json"
    stage profile_search_256_bf16 "${T_PROF_SEARCH_BF16:-80}" python3 benchmarks/profile_search.py --batch-sizes 256 \
      --candidate-batch 4 --gn-rotation-batch 2 --dtype bfloat16 --json "$OUT/profile_search_256_bf16.json"
    # on one H200, 2026-12-21 evening: compiled in 46 s, the first decision not done 254 s later: T_SEARCH_256=540 alone
    stage search_256 "${T_SEARCH_256:-0}" python3 $SR --gn-preset shipped --candidate-batch 4 --gn-rotation-batch 2 \
      --real-batch-sizes 256 --real-repeats 0 --json "$OUT/bench_search_256.json"
    # (printed nothing within 70 s on one H100, 2026-12-21: give it T_PROFILE=150 or more)
    stage profile_contacts "${T_PROFILE:-0}" python3 benchmarks/profile_step.py --batch 8192 --variants base contacts96 \
      --no-groups --json "$OUT/profile_contacts.json"
    # the push primitive through MJX vs the C engine on the node's cores (#2; on an H200 and an H100 so far):
    # off unless T_PHYSICS is set (on one H100, 2026-12-21: settling the 8,192 scenes 102-155 s, compiling
    # the push 231 s, the timed pushes and the C engine under a minute: give it 420 s)
    stage physics "${T_PHYSICS:-0}" python3 $PB --no-grasps --no-renders --out "$OUT/bench_physics.json"
    # (150 s printed only its header on one H200, 2026-12-21 evening: T_VS=300 or more, or the table plan)
    eval_stage table_vft_simple_vft "${T_VS:-0}" vft-simple-vft --scenes vft-simple --planner vft \
      --plan-batch "${PLAN_BATCH:-32}" --candidate-batch 4 --gn-rotation-batch 2
    ;;
  decisions)  # #5: whole VFT decisions with the shipped nets at VFT's budget (no simulator: carry .whl_fit,
              # GPU_NEEDS=fit). One episode with its scores one call per state and batched per iteration;
              # then where a batched decision's time goes as the batch grows: the model calls and the whole
              # decision at 64 episodes, the whole decision alone at 128 (at 256 it was 3x its calls, at 16 1.11x)
    for bs in no-batch-scores batch-scores; do
      stage "decision_1_$bs" "${T_DEC1:-90}" python3 benchmarks/profile_search.py --batch-sizes 1 --no-pieces --decision \
        "--$bs" --json "$OUT/decision_1_$bs.json"
    done
    stage profile_search_64 "${T_PROF_64:-200}" python3 benchmarks/profile_search.py --batch-sizes 64 \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --batch-scores --json "$OUT/profile_search_64.json"
    stage decision_64 "${T_DEC64:-0}" python3 benchmarks/profile_search.py --batch-sizes 64 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --batch-scores --json "$OUT/decision_64.json"
    stage decision_128 "${T_DEC128:-150}" python3 benchmarks/profile_search.py --batch-sizes 128 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --batch-scores --json "$OUT/decision_128.json"
    # at the issue's 256 episodes (#5's floor: 20 decisions/s), with search.guard.when (off unless T_DEC256 is set)
    stage decision_256 "${T_DEC256:-0}" python3 benchmarks/profile_search.py --batch-sizes 256 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --batch-scores --json "$OUT/decision_256.json"
    # one episode's decision with the GPU-sized DIPN (nets/weights/dipn_gpu, 2.68 M parameters) in place of the shipped one
    stage decision_1_dipn_gpu "${T_DEC1_DIPN_GPU:-0}" python3 benchmarks/profile_search.py --batch-sizes 1 --no-pieces \
      --decision --batch-scores --weights nets/weights/dipn_gpu --json "$OUT/decision_1_dipn_gpu.json"
    # the stems as space-to-depth convs (nets.layers.space_to_depth_conv7s2: same weights and result), at 64 episodes
    stage decision_64_s2d "${T_DEC64_S2D:-0}" python3 benchmarks/profile_search.py --batch-sizes 64 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --batch-scores --stem-impl space_to_depth \
      --json "$OUT/decision_64_s2d.json"
    # fewer, larger GN passes at 256 episodes (GN_ROT rotations per pass, default 8, against 2 above; more memory)
    stage decision_256_rot "${T_DEC256_ROT:-0}" python3 benchmarks/profile_search.py --batch-sizes 256 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch "${GN_ROT:-8}" --decision --batch-scores --json "$OUT/decision_256_rot.json"
    stage decision_256_bf16 "${T_DEC256_BF16:-0}" python3 benchmarks/profile_search.py --batch-sizes 256 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --batch-scores --dtype bfloat16 \
      --json "$OUT/decision_256_bf16.json"
    # the search's children scored with the GN on a GN_WIN (default 128) px square of each rotated frame around the
    # target (search.models.make_net_fns(gn_window_px=), the root's GroupNorm statistics; GN_ROT_WIN rotations per pass)
    stage profile_search_64_win "${T_PROF_64_WIN:-0}" python3 benchmarks/profile_search.py --batch-sizes 64 \
      --candidate-batch 4 --gn-rotation-batch "${GN_ROT_WIN:-8}" --gn-window-px "${GN_WIN:-128}" --decision --batch-scores \
      --json "$OUT/profile_search_64_win.json"
    stage decision_256_win "${T_DEC256_WIN:-0}" python3 benchmarks/profile_search.py --batch-sizes 256 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch "${GN_ROT_WIN:-8}" --gn-window-px "${GN_WIN:-128}" --decision --batch-scores \
      --json "$OUT/decision_256_win.json"
    # the same with DEC256_WIN_ARGS added (e.g. "--stem-impl space_to_depth --candidate-batch 16"; later flags win)
    stage decision_256_win_var "${T_DEC256_WIN_VAR:-0}" python3 benchmarks/profile_search.py --batch-sizes 256 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch "${GN_ROT_WIN:-8}" --gn-window-px "${GN_WIN:-128}" --decision --batch-scores \
      ${DEC256_WIN_ARGS:-} --json "$OUT/decision_256_win_var.json"
    # the 256-episode windowed decision with one named variant per stage (T_DEC256_VARS s each, default 175;
    # DEC256_VARIANTS picks them; none unless set). A name is tokens joined by "_": cbN candidate chunks of N
    # (--candidate-batch), s2d the space-to-depth stems, mN roll-out picks of N candidates per round (the same
    # picks), whole the window's scores read from whole maps (as before 2026-12-25 09:00), denseN the guarded
    # calls made for the episodes that need them only, in N chunks (--dense-parts), term VFT's terminal Q (nodes
    # end on a good enough grasp, so iterations need less work), lazy a node's children proposed when the selection
    # first reaches it (--lazy-expand). E.g. "cb64 cb64_dense4 cb64_dense4_term cb64_dense8_lazy"
    for v in ${DEC256_VARIANTS:-}; do
      va=""
      for tok in ${v//_/ }; do
        case $tok in
          cb[0-9]*) va="$va --candidate-batch ${tok#cb}" ;; m[0-9]*) va="$va --rollout-candidates ${tok#m}" ;;
          dense[0-9]*) va="$va --dense-parts ${tok#dense}" ;; s2d) va="$va --stem-impl space_to_depth" ;;
          whole) va="$va --no-window-scores" ;; term) va="$va --vft-terminal" ;; lazy) va="$va --lazy-expand" ;;
          *) echo "DEC256_VARIANTS: unknown token $tok in $v" >&2; va="SKIP"; break ;;
        esac
      done
      [ "$va" = SKIP ] && continue
      stage "decision_256_win_$v" "${T_DEC256_VARS:-175}" python3 benchmarks/profile_search.py --batch-sizes 256 \
        --no-pieces --candidate-batch 4 --gn-rotation-batch "${GN_ROT_WIN:-8}" --gn-window-px "${GN_WIN:-128}" --decision \
        --batch-scores $va --json "$OUT/decision_256_win_$v.json"
    done
    # the same on all 16 slots of the bench scene (its 8 objects' slots alone above: search/slots.py)
    stage decision_256_win_all_slots "${T_DEC256_WIN_ALL:-0}" python3 benchmarks/profile_search.py --batch-sizes 256 \
      --no-pieces --candidate-batch 4 --gn-rotation-batch "${GN_ROT_WIN:-8}" --gn-window-px "${GN_WIN:-128}" --decision \
      --batch-scores --no-compact-slots --json "$OUT/decision_256_win_all_slots.json"
    stage decision_256_win_bf16 "${T_DEC256_WIN_BF16:-0}" python3 benchmarks/profile_search.py --batch-sizes 256 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch "${GN_ROT_WIN:-8}" --gn-window-px "${GN_WIN:-128}" --decision --batch-scores \
      --dtype bfloat16 --json "$OUT/decision_256_win_bf16.json"
    # the windowed decision at 64 episodes (the card is full there) with its DIPN and GN calls made cheaper, each
    # variant its own stage (T_DEC64_WIN_VAR s each; DEC64_VARIANTS picks them): the stems as space-to-depth
    # convs (same weights and result) and larger candidate chunks (DIPN on 16 or 64 x 64 scenes per call, not 4 x 64)
    for v in ${DEC64_VARIANTS:-base s2d cb16 s2d_cb16 cb64}; do
      case $v in
        base) va="" ;; s2d) va="--stem-impl space_to_depth" ;; cb16) va="--candidate-batch 16" ;;
        cb64) va="--candidate-batch 64" ;; s2d_cb16) va="--stem-impl space_to_depth --candidate-batch 16" ;;
        *) echo "DEC64_VARIANTS: unknown variant $v" >&2; continue ;;
      esac
      stage "decision_64_win_$v" "${T_DEC64_WIN_VAR:-0}" python3 benchmarks/profile_search.py --batch-sizes 64 --no-pieces \
        --candidate-batch 4 --gn-rotation-batch "${GN_ROT_WIN:-8}" --gn-window-px "${GN_WIN:-128}" --decision --batch-scores \
        $va --json "$OUT/decision_64_win_$v.json"
    done
    # where the whole decision's device time goes, by this repository's source lines (benchmarks/trace_search.py,
    # 10 iterations), at 16, 64 and 128 episodes: what grows faster than the batch (TRACE_ARGS: more
    # trace_search.py flags, e.g. "--gn-window-px 128 --gn-rotation-batch 8" for the windowed GN)
    for b in 16 64 128; do
      stage "trace_$b" "$(eval echo "\${T_TRACE_$b:-0}")" python3 benchmarks/trace_search.py --batch-size "$b" --iterations 10 \
        --trace-dir "/tmp/trace_$b" --json "$OUT/trace_$b.json" ${TRACE_ARGS:-}
    done
    stage decision_64_no_batch_scores "${T_DEC64N:-0}" python3 benchmarks/profile_search.py --batch-sizes 64 --no-pieces \
      --candidate-batch 4 --gn-rotation-batch 2 --decision --no-batch-scores --json "$OUT/decision_64_no_batch_scores.json"
    ;;
  table)  # the task table's first rows with the shipped weights (#6): physics in the C engine on the node's
           # cores, nets and search on the GPU; the benchmark scene files carried in .bench (MJX_CLUTTER_BENCHMARKS).
           # A 10-minute call holds about 3 runs per case of VFT at its budget (300 episodes did not pass their first
           # step in 250 s on one H200) or 5 of the others (about 130 s each on one H100, 2026-12-24); PRIOR= resumes
           # a cut stage. The plan batch of the stages without --plan-batch is fitted to the device (plan_memory.py).
           # On one H200 (2026-12-24 night) compiles took about twice the H100's (VFT 58-70 s, one-step's fitted
           # chunk over 90 s uncached, grasp-only 31 s): there T_VS1 >= 150, T_VSG/T_VHG >= 60, and VFT hard
           # (T_VH, 66 episodes at 24 s per step of 66) in a call of its own with T_VH=540.
    # VFT_CB: children per chunk of an expansion (16 since 2026-12-25, 4 before: larger chunks made the windowed
    # decision about 1.1x faster at 64 and 256 episodes on one H200, docs/benchmarks.md)
    eval_stage table_vft_simple_vft "${T_VS:-300}" vft-simple-vft --scenes vft-simple --planner vft \
      --runs "${VFT_RUNS:-3}" --plan-batch "${PLAN_BATCH:-32}" --candidate-batch "${VFT_CB:-16}" --gn-rotation-batch 2
    # VFT hard at VFT's budget (22 cases: 66 episodes at 3 runs, in two chunks of 33; off unless set)
    eval_stage table_vft_hard_vft "${T_VH:-0}" vft-hard-vft --scenes vft-hard --planner vft \
      --runs "${VFT_RUNS:-3}" --plan-batch "${PLAN_BATCH_VH:-33}" --candidate-batch "${VFT_CB:-16}" --gn-rotation-batch 2
    # the same with the children scored by the GN on a 128 px window around the target (--gn-window-px; off unless set)
    eval_stage table_vft_simple_vft_win "${T_VSW:-0}" vft-simple-vft-win --scenes vft-simple --planner vft \
      --runs "${VFT_RUNS:-3}" --plan-batch "${PLAN_BATCH:-32}" --candidate-batch "${VFT_CB:-16}" --gn-rotation-batch 8 \
      --gn-window-px "${GN_WIN:-128}"
    R=(--runs "${RUNS:-5}" --gn-rotation-batch 4)
    eval_stage table_vft_simple_one_step "${T_VS1:-140}" vft-simple-one-step --scenes vft-simple --planner one-step "${R[@]}"
    eval_stage table_dipn_hard_dipn "${T_DH:-140}" dipn-hard-dipn --scenes dipn-hard --planner dipn "${R[@]}"
    eval_stage table_dipn_hard_dipn_gn_gpu "${T_DHG:-0}" dipn-hard-dipn-gn-gpu --scenes dipn-hard --planner dipn \
      --weights nets/weights/gn_gpu "${R[@]}"
    eval_stage table_vft_hard_one_step "${T_VH1:-0}" vft-hard-one-step --scenes vft-hard --planner one-step "${R[@]}"
    # one-step retrieval with the 3.1 M-parameter gn_gpu (0.920 grasp accuracy against gn_cpu's 0.867)
    eval_stage table_vft_simple_one_step_gn_gpu "${T_VS1G:-0}" vft-simple-one-step-gn-gpu --scenes vft-simple \
      --planner one-step --weights nets/weights/gn_gpu "${R[@]}"
    eval_stage table_vft_hard_one_step_gn_gpu "${T_VH1G:-0}" vft-hard-one-step-gn-gpu --scenes vft-hard \
      --planner one-step --weights nets/weights/gn_gpu "${R[@]}"
    eval_stage table_vpg_hard_dipn "${T_VPG:-0}" vpg-hard-dipn --scenes vpg-hard --planner dipn "${R[@]}"
    eval_stage table_gopg_vft "${T_GOPG:-0}" gopg-vft --scenes gopg --planner vft \
      --runs "${VFT_RUNS:-3}" --plan-batch "${PLAN_BATCH:-32}" --candidate-batch "${VFT_CB:-16}" --gn-rotation-batch 2
    # random 30-object drops (10 scenes; about 30 actions an episode), the originals' grasp removal (auto)
    eval_stage table_random30_dipn "${T_R30:-0}" random30-dipn --scenes random-30 --planner dipn "${R[@]}"
    # the baselines: no search, so cheap (seconds of planning per call)
    eval_stage table_vft_simple_grasp_only "${T_VSG:-0}" vft-simple-grasp-only --scenes vft-simple \
      --planner grasp-only "${R[@]}"
    eval_stage table_vft_simple_random_push "${T_VSR:-0}" vft-simple-random-push --scenes vft-simple \
      --planner random-push "${R[@]}"
    eval_stage table_vft_hard_grasp_only "${T_VHG:-0}" vft-hard-grasp-only --scenes vft-hard --planner grasp-only "${R[@]}"
    eval_stage table_vft_hard_random_push "${T_VHR:-0}" vft-hard-random-push --scenes vft-hard \
      --planner random-push "${R[@]}"
    # sweeps (off unless set; each grid point its own rows in one vectorised program): the one-step planner's
    # grasp threshold (its grasp success on VFT simple was 94-96 % at 0.8, the GN's test grasps scored 0.8-0.9
    # succeed 88.9 %), and VFT with a node whose target Q passes 0.8 terminal (the executed policy grasps there,
    # so the search need not value what lies beyond it) beside VFT's 1.0
    eval_stage table_vft_simple_one_step_q "${T_VS1Q:-0}" vft-simple-one-step-q --scenes vft-simple --planner one-step \
      "${R[@]}" --sweep.grasp-q-threshold 0.8 0.9 0.95
    eval_stage table_vft_simple_vft_terminal "${T_VST:-0}" vft-simple-vft-terminal --scenes vft-simple --planner vft \
      --runs "${VFT_RUNS:-3}" --plan-batch "${PLAN_BATCH_SWEEP:-30}" --candidate-batch "${VFT_CB:-16}" --gn-rotation-batch 2 \
      --sweep.terminal-q 1.0 0.8  # 2 grid points x 30 episodes = 60 episodes: two chunks of 30
    # the physics-oracle VFT (its search simulates every push in MJX on the GPU)
    eval_stage table_vft_simple_oracle "${T_VSO:-0}" vft-simple-oracle --scenes vft-simple --planner vft-oracle \
      --runs "${VFT_RUNS:-3}" --plan-batch "${PLAN_BATCH:-32}"
    ;;
  *) echo "usage: $0 gn|dipn|physics|nets|combo|dipn_carried|gn_carried|owed|decisions|table" >&2; exit 2 ;;
esac
[ -n "$side_pid" ] && { wait "$side_pid"; grep -v -e '^WARNING: Nan' -e '^$' "$OUT/side_push.log" | tail -n 3; }
echo "=== plan $1 done $(date -u +%T)"
