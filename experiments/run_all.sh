#!/usr/bin/env bash
# Issue 7: the small pipeline run, then every experiment on top of it, in the order of what
# they tell (each resumes where it stopped; rerun the same command after an interruption).
#
#   experiments/run_all.sh [BASE_RUN] [EVAL_EPISODES]
#
# On 2 CPU cores: the pipeline 21-40 min, then 8-15 min per experiment point (one fine-tuning
# + 50 evaluation episodes, two points at once; stack points about 1.5x, pre-training variants more).
set -euo pipefail
BASE=${1:-runs/small}
EVAL=${2:-50}
cd "$(dirname "$0")/.."
run() { echo "+ $*"; "$@"; }
[ -f "$BASE/report.json" ] || run rpt-torchrl pipeline --preset small --out "$BASE" --quiet
mkdir -p results/small_preset
cp "$BASE/report.md" "$BASE/report.json" "$BASE/success.png" results/small_preset/
common=(--base "$BASE" --eval-episodes "$EVAL")
run python experiments/vision_pooling.py "${common[@]}" --task pick --pools mean keypoints --inits scratch rpt
run python experiments/privileged_position.py "${common[@]}" --task pick --demos 25 50 100 --inits rpt scratch
run python experiments/sample_complexity.py "${common[@]}" --task pick --demos 10 25 50 100
run python experiments/finetune_modes.py "${common[@]}" --task pick --demos 100 --modes head 1 2 3 all
run python experiments/pretrain_variants.py "${common[@]}" --study context_length
run python experiments/pretrain_variants.py "${common[@]}" --study masking
run python experiments/sample_complexity.py "${common[@]}" --task stack --demos 25 50 100
# its scratch and pick+bin_pick rows are the stack 50-demo points above, linked rather than trained again
run python experiments/cross_task.py "${common[@]}" --task stack --demos 50 \
    --points-from runs/experiments/sample_complexity/stack
# the masking pre-trainings again, fine-tuned where pre-training helped: 50 stack demos
run python experiments/pretrain_variants.py "${common[@]}" --study masking --task stack --demos 50 \
    --points-from runs/experiments/sample_complexity/stack
