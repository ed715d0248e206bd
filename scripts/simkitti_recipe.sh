#!/usr/bin/env bash
# The shipped model's recipe, end to end on a 2-core CPU machine (about 2 hours: 2 h 1.5 min measured end to end;
# FULL=1 about 1 h 30 min more):
#   SimKITTI-v1 (simulate) -> shards (prepare) -> the `small` model, 2 hierarchical iterations with
#   motion augmentation (train, stage 1) -> 2 more epochs of each iteration at a quarter of the
#   learning rate, without augmentation (train --init-from, stage 2: the shipped model's network) ->
#   the fine-level refinement, an extension (train-refine, beside stage 2's iteration 2; the shipped
#   model's refine/) -> 09 and 10 with the baselines and the deep estimators,
#   the paper's network alone (refine=none) and refined (evaluate) -> reports/simkitti (report).
#
#   bash scripts/simkitti_recipe.sh [WORK_DIR] [REPORT_DIR]      (defaults runs/simkitti-v1, reports/simkitti)
#
# The two cores are kept busy by running what does not depend on each other side by side, one
# thread each (so every training is exactly the single-threaded one that made the shipped model):
#   core 1: stage 1 iteration 1   | stage 1 iteration 2 | stage 2 iteration 2                  | deep rows of
#   core 2: baselines' evaluation | stage 2 iteration 1 | refinement, iteration-1 deep rows  | iterations 1+2
# (stage 2's iteration 1 starts from stage 1's iteration 1 alone, so it need not wait for stage 1's
# iteration 2; `train --iterations 1`, then `train --resume --iterations 2`, trains exactly what one
# `train --iterations 2` would.)
# FULL=1 adds the sampling ensemble's rows (deep --param samples=8) and the temporal models over
# stage 1 (train-temporal): the committed report/simkitti holds them.
# Every step resumes when rerun: finished trainings and evaluations are skipped (FULL=1 after the
# default recipe trains only the temporal models and evaluates only what changed).
# Set TOY=1 for the same pipeline at toy size in a minute (what CI runs: tests/test_recipe.py).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${1:-runs/simkitti-v1}"
REPORT="${2:-reports/simkitti}"
K="${KITTIODOM:-.venv/bin/kittiodom}"
FULL="${FULL:-0}"
export KITTIODOM_NO_PROGRESS="${KITTIODOM_NO_PROGRESS:-0}"

PROTOCOL="${PROTOCOL:-simkitti-v1}" SAMPLING=2k+1k PRESET=small EPOCHS=2 LR_STEP=1 THREADS=1 WORKERS=2
SAMPLES=8   # the test-time sampling ensemble's size (deep --param samples=K), FULL=1
FT_EPOCHS=2 FT_LR=2.5e-4   # stage 2: where stage 1's schedule (1e-3 halved each epoch) would go on
REFINE_EPOCHS=3            # the fine-level refinement (train-refine)
# temporal model (FULL=1), per level: epochs, lr step, extra options (each level within about 45 min on one core)
TEMPORAL=("fclf 10 4 --param run_length=1" "posf 5 2" "pref 2 1")
SAMPLED_ICP=""   # extra --params of ICP on the sampled clouds
if [ "${TOY:-0}" = "1" ]; then
  PROTOCOL=simkitti-toy SAMPLING=256+128 PRESET=tiny EPOCHS=1 THREADS=1 WORKERS=1 FT_EPOCHS=1 SAMPLES=2 REFINE_EPOCHS=1
  SAMPLED_ICP="--param normal_radius=5"   # 384 points: a 1 m ball holds too few for a normal
  TEMPORAL=("fclf 1 1" "posf 1 1" "pref 1 1")
fi
DATA="$WORK/data" VAL="$WORK/data-validation" SHARDS="$WORK/shards" RUN="$WORK/model" EVAL="$WORK/eval"
FINAL="$WORK/model-finetuned"   # the shipped model's network
REFINE="$WORK/refine"           # its fine-level refinement (shipped as the model's refine/)
mkdir -p "$WORK"

step() { echo "== $* ($(date +%H:%M:%S))"; }
# a background step's exit status; its log is printed when it failed
finish() { if ! wait "$1"; then cat "$2"; exit 1; fi; }
resume_flag() { if [ -f "$1/run.json" ]; then echo --resume; fi; }
resume_flag_refine() { if [ -f "$REFINE/last.pt" ]; then echo --resume; fi; }
# evaluate_once OUT ARGS...: `evaluate ARGS --out OUT`, unless OUT was already written by the same
# arguments (an interrupted evaluation resumes by itself; a finished one is not redone, and of one
# with other arguments --reuse keeps the estimates of the rows that did not change; after editing
# kittiodom's estimators without a new version, remove WORK/eval to evaluate them afresh)
evaluate_once() {
  local out=$1; shift
  if [ -f "$out.args" ] && [ "$(cat "$out.args")" = "$*" ] && [ -f "$out/comparison.json" ]; then
    echo "$out: already evaluated with these arguments"; return 0
  fi
  $K evaluate "$@" --out "$out" --reuse || return 1
  printf '%s' "$*" > "$out.args"
}
stage1() {   # stage1 ITERATIONS
  # shellcheck disable=SC2046
  $K train --shards "$SHARDS/train" --val-shards "$SHARDS/val" --out "$RUN" --preset "$PRESET" \
    --iterations "$1" --epochs "$EPOCHS" --lr-step "$LR_STEP" --param augment=1.0 --threads "$THREADS" \
    --seed 0 $(resume_flag "$RUN")
}
stage2() {   # stage2 ITERATIONS
  # shellcheck disable=SC2046
  $K train --shards "$SHARDS/train" --val-shards "$SHARDS/val" --out "$FINAL" --preset "$PRESET" \
    --iterations "$1" --epochs "$FT_EPOCHS" --lr "$FT_LR" --lr-step 1 --init-from "$RUN" \
    --param augment=0 --param ohem_start=1.0 --threads "$THREADS" --seed 0 $(resume_flag "$FINAL")
}

step simulate
$K simkitti --out "$DATA" --validation-out "$VAL" --protocol "$PROTOCOL" --workers "$WORKERS"

step prepare
$K prepare --dataset "$DATA" --sequences 00-08 --train-sequences 00-08 --sampling "$SAMPLING" --augment \
  --out "$SHARDS/train" --workers "$WORKERS"
$K prepare --dataset "$VAL" --sequences 08 --train-sequences 08 --sampling "$SAMPLING" --out "$SHARDS/val"

step stage1-iteration1
# the baselines (they need no model) on one core, beside stage 1's iteration 1 on the other
# ICP three ways, each from constant velocity (the previous estimate) and from the identity: on the voxelized
# scan with the default 1 m correspondence gate, with a 0.3 m gate, and on the paper's sampled clouds
ICP=()
for v in "icp:" "icp-gate0.3:--param max_correspondence_distance=0.3" \
         "icp-sampled:--param input=sampled --param sampling=$SAMPLING $SAMPLED_ICP"; do
  NAME=${v%%:*} OPTS=${v#*:}
  # shellcheck disable=SC2206
  ICP+=(--estimator icp $OPTS --label "$NAME" --estimator icp $OPTS --param init=identity --label "$NAME-from-identity")
done
evaluate_once "$EVAL/baselines" --estimator identity --estimator constant-velocity "${ICP[@]}" \
  --estimator kiss-icp --dataset "$DATA" --sequences 09 10 --workers 1 > "$WORK/baselines.log" 2>&1 &
BASE_PID=$!

stage1 1

step stage1-iteration2
finish "$BASE_PID" "$WORK/baselines.log"
# beside it, stage 2's iteration 1 (it starts from stage 1's iteration 1)
stage2 1 > "$WORK/stage2-iteration1.log" 2>&1 &
FT1_PID=$!
stage1 2
finish "$FT1_PID" "$WORK/stage2-iteration1.log"

step stage2-iteration2
# beside it, the rows that need no iteration 2 of stage 2: iteration 1 of the shipped model, and stage 1
# the paper's network alone (refine=none), and with the fine-level refinement
IT1=(--estimator "deep:$FINAL" --param iterations=1 --param refine=none --param "threads=$THREADS" --label deep-it1
     --estimator "deep:$FINAL" --param iterations=1 --param "refine=$REFINE" --param "threads=$THREADS"
     --label deep-it1-refined)
if [ "$FULL" = "1" ]; then
  IT1+=(--estimator "deep:$FINAL" --param iterations=1 --param "samples=$SAMPLES" --param refine=none
        --param "threads=$THREADS" --label "deep-it1-s$SAMPLES")
fi
# roll and pitch from the road planes (deep --param level=ground)
IT1+=(--estimator "deep:$FINAL" --param iterations=1 --param level=ground --param refine=none --param "threads=$THREADS"
      --label deep-it1-level --estimator "deep:$RUN" --param refine=none --param "threads=$THREADS" --label deep-stage1)
# first the fine-level refinement (an extension: train-refine needs no network, only the shards' pairs)
# shellcheck disable=SC2046
{ $K train-refine --shards "$SHARDS/train" --val-shards "$SHARDS/val" --out "$REFINE" --epochs "$REFINE_EPOCHS" \
    --threads "$THREADS" $(resume_flag_refine) &&
  evaluate_once "$EVAL/deep-it1" "${IT1[@]}" --dataset "$DATA" --sequences 09 10 --workers 1; } \
  > "$WORK/evaluate-iteration1.log" 2>&1 &
EVAL1_PID=$!
stage2 2
finish "$EVAL1_PID" "$WORK/evaluate-iteration1.log"

step evaluate
NONE=(--param refine=none --param "threads=$THREADS")
DEEP=(--estimator "deep:$FINAL" "${NONE[@]}" --label deep-it2
      --estimator "deep:$FINAL" --param "refine=$REFINE" --param "threads=$THREADS" --label deep-it2-refined)
if [ "$FULL" = "1" ]; then
  DEEP+=(--estimator "deep:$FINAL" --param "samples=$SAMPLES" "${NONE[@]}" --label "deep-it2-s$SAMPLES")
fi
DEEP+=(--estimator "deep:$FINAL" --param level=ground "${NONE[@]}" --label deep-it2-level)
if [ "$FULL" = "1" ]; then
  DEEP+=(--estimator "deep:$FINAL" --param level=ground --param "samples=$SAMPLES" "${NONE[@]}"
         --label "deep-it2-s$SAMPLES-level")
fi
evaluate_once "$EVAL/deep" "${DEEP[@]}" \
  --estimator "deep+icp:$FINAL" "${NONE[@]}" --label deep+icp \
  --estimator "deep+icp:$FINAL" "${NONE[@]}" --param icp_input=voxel --label deep+icp-voxel \
  --estimator "deep+icp:$FINAL" "${NONE[@]}" --param icp_input=voxel \
  --param icp_max_correspondence_distance=0.3 --label deep+icp-gate0.3 \
  --estimator "deep+icp:$FINAL" --param "refine=$REFINE" --param "threads=$THREADS" --param icp_input=voxel \
  --param icp_max_correspondence_distance=0.3 --label deep-refined+icp-gate0.3 \
  --dataset "$DATA" --sequences 09 10 --workers "$WORKERS"
EVALS=("$EVAL/baselines" "$EVAL/deep-it1" "$EVAL/deep")

if [ "$FULL" = "1" ]; then
  step train-temporal
  # the paper's temporal model over stage 1's iteration 1 (docs/temporal.md)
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
  evaluate_once "$EVAL/temporal" "${TEMPORAL_EST[@]}" --dataset "$DATA" --sequences 09 10 --workers "$WORKERS"
  EVALS+=("$EVAL/temporal")
fi

step report
$K report "${EVALS[@]}" --out "$REPORT" --literature paper \
  --title "SimKITTI-v1: the paper's protocol on simulated KITTI (train 00-08, test 09 and 10)"
step done
