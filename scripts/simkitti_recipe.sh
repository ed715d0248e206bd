#!/usr/bin/env bash
# The shipped model's recipe, end to end on a 2-core CPU machine (about 3 h 35 min, estimated from its stages):
#   SimKITTI-v1 (simulate) -> shards (prepare) -> the `small` model, 2 hierarchical iterations with
#   motion augmentation (train, stage 1; the baselines are evaluated beside it) -> 2 more epochs of each iteration at a quarter of the learning
#   rate, without augmentation (train --init-from, stage 2: the shipped model), beside it the temporal model over stage 1's
#   FCLF / POSF / PREF features (train-temporal) -> 09 and 10 with every estimator (evaluate)
#   -> reports/simkitti (report).
#
#   bash scripts/simkitti_recipe.sh [WORK_DIR] [REPORT_DIR]      (defaults runs/simkitti-v1, reports/simkitti)
#
# Every step resumes when rerun (finished steps are skipped by the commands themselves).
# Set TOY=1 for the same pipeline at toy size in a minute (what CI runs: tests/test_recipe.py).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${1:-runs/simkitti-v1}"
REPORT="${2:-reports/simkitti}"
K="${KITTIODOM:-.venv/bin/kittiodom}"
export KITTIODOM_NO_PROGRESS="${KITTIODOM_NO_PROGRESS:-0}"

PROTOCOL=simkitti-v1 SAMPLING=2k+1k PRESET=small EPOCHS=2 LR_STEP=1 ITERATIONS=2 THREADS=1 WORKERS=2
SAMPLES=8   # the test-time sampling ensemble's size (deep --param samples=K)
FT_EPOCHS=2 FT_LR=2.5e-4   # stage 2: where stage 1's schedule (1e-3 halved each epoch) would go on
# temporal model, per level: epochs, lr step, extra options (each level within about 45 min on one core)
TEMPORAL=("fclf 10 4 --param run_length=1" "posf 5 2" "pref 2 1")
if [ "${TOY:-0}" = "1" ]; then
  PROTOCOL=simkitti-toy SAMPLING=256+128 PRESET=tiny EPOCHS=1 THREADS=1 WORKERS=1 FT_EPOCHS=1 SAMPLES=2
  TEMPORAL=("fclf 1 1" "posf 1 1" "pref 1 1")
fi
DATA="$WORK/data" VAL="$WORK/data-validation" SHARDS="$WORK/shards" RUN="$WORK/model" EVAL="$WORK/eval"
FINAL="$WORK/model-finetuned"   # the shipped model

step() { echo "== $* ($(date +%H:%M:%S))"; }

step simulate
$K simkitti --out "$DATA" --validation-out "$VAL" --protocol "$PROTOCOL" --workers "$WORKERS"

step prepare
$K prepare --dataset "$DATA" --sequences 00-08 --train-sequences 00-08 --sampling "$SAMPLING" --augment \
  --out "$SHARDS/train" --workers "$WORKERS"
$K prepare --dataset "$VAL" --sequences 08 --train-sequences 08 --sampling "$SAMPLING" --out "$SHARDS/val"

step evaluate-baselines
# on one core, beside stage 1's training on the other (the baselines need no model)
# ICP three ways, each from constant velocity (the previous estimate) and from the identity: on the voxelized
# scan with the default 1 m correspondence gate, with a 0.3 m gate, and on the paper's sampled clouds
ICP=()
for v in "icp:" "icp-gate0.3:--param max_correspondence_distance=0.3" \
         "icp-sampled:--param input=sampled --param sampling=$SAMPLING"; do
  NAME=${v%%:*} OPTS=${v#*:}
  # shellcheck disable=SC2206
  ICP+=(--estimator icp $OPTS --label "$NAME" --estimator icp $OPTS --param init=identity --label "$NAME-from-identity")
done
$K evaluate --estimator identity --estimator constant-velocity "${ICP[@]}" \
  --estimator kiss-icp --dataset "$DATA" --sequences 09 10 --out "$EVAL/baselines" --workers 1 \
  > "$WORK/baselines.log" 2>&1 &
BASE_PID=$!

step train
if [ -f "$RUN/run.json" ]; then RESUME=--resume; else RESUME=; fi
$K train --shards "$SHARDS/train" --val-shards "$SHARDS/val" --out "$RUN" --preset "$PRESET" \
  --iterations "$ITERATIONS" --epochs "$EPOCHS" --lr-step "$LR_STEP" --param augment=1.0 --threads "$THREADS" \
  --seed 0 $RESUME

step finetune
# stage 2 on one core, the temporal trainings on the other
if [ -f "$FINAL/run.json" ]; then FT_RESUME=--resume; else FT_RESUME=; fi
$K train --shards "$SHARDS/train" --val-shards "$SHARDS/val" --out "$FINAL" --preset "$PRESET" \
  --iterations "$ITERATIONS" --epochs "$FT_EPOCHS" --lr "$FT_LR" --lr-step 1 --init-from "$RUN" \
  --param augment=0 --param ohem_start=1.0 --threads "$THREADS" --seed 0 $FT_RESUME > "$WORK/finetune.log" 2>&1 &
FT_PID=$!

step train-temporal
TEMPORAL_EST=()
for spec in "${TEMPORAL[@]}"; do
  read -r LEVEL T_EPOCHS T_STEP T_EXTRA <<< "$spec"
  if [ -f "$WORK/temporal-$LEVEL/temporal.json" ]; then T_RESUME=--resume; else T_RESUME=; fi
  # shellcheck disable=SC2086
  $K train-temporal --from "$RUN" --features "$LEVEL" --shards "$SHARDS/train" --val-shards "$SHARDS/val" \
    --cache "$WORK/temporal-cache" --out "$WORK/temporal-$LEVEL" --epochs "$T_EPOCHS" --lr-step "$T_STEP" \
    --threads "$THREADS" $T_EXTRA $T_RESUME
  TEMPORAL_EST+=(--estimator "deep-temporal:$WORK/temporal-$LEVEL" --param "threads=$THREADS" --label "deep-temporal-$LEVEL")
done

if ! wait "$FT_PID"; then cat "$WORK/finetune.log"; exit 1; fi

step evaluate
if ! wait "$BASE_PID"; then cat "$WORK/baselines.log"; exit 1; fi
DEEP=()
for k in $(seq 1 "$ITERATIONS"); do
  DEEP+=(--estimator "deep:$FINAL" --param "iterations=$k" --param "threads=$THREADS" --label "deep-it$k")
  DEEP+=(--estimator "deep:$FINAL" --param "iterations=$k" --param "samples=$SAMPLES" --param "threads=$THREADS"
         --label "deep-it$k-s$SAMPLES")
  # roll and pitch from the road planes (deep --param level=ground)
  DEEP+=(--estimator "deep:$FINAL" --param "iterations=$k" --param level=ground --param "threads=$THREADS"
         --label "deep-it$k-level")
done
DEEP+=(--estimator "deep:$FINAL" --param level=ground --param "samples=$SAMPLES" --param "threads=$THREADS"
       --label "deep-it$ITERATIONS-s$SAMPLES-level")
$K evaluate "${DEEP[@]}" --estimator "deep:$RUN" --param "threads=$THREADS" --label deep-stage1 \
  --estimator "deep+icp:$FINAL" --param "threads=$THREADS" --label deep+icp \
  --estimator "deep+icp:$FINAL" --param "threads=$THREADS" --param icp_input=voxel --label deep+icp-voxel \
  --estimator "deep+icp:$FINAL" --param "threads=$THREADS" --param icp_input=voxel \
  --param icp_max_correspondence_distance=0.3 --label deep+icp-gate0.3 \
  --dataset "$DATA" --sequences 09 10 \
  --out "$EVAL/deep" --workers "$WORKERS"
$K evaluate "${TEMPORAL_EST[@]}" --dataset "$DATA" --sequences 09 10 --out "$EVAL/temporal" --workers "$WORKERS"

step report
$K report "$EVAL/baselines" "$EVAL/deep" "$EVAL/temporal" --out "$REPORT" --literature paper \
  --title "SimKITTI-v1: the paper's protocol on simulated KITTI (train 00-08, test 09 and 10)"
step done
