#!/usr/bin/env bash
# Issues 18 and 19: the peer-method grids and the ALOHA studies, in the order the issues need them.
# Every step resumes, and every finished point is restored from results/*/points/, so after a lost
# machine the same command goes on where the committed points stop (commit them as they land:
# experiments/commit_points.sh beside it).
#
#   experiments/run_peers.sh [WORK_DIR]      # default runs; the small base run is WORK_DIR/small
#
# On 2 CPU cores (two jobs at a time): the small base run 17-40 min; a diffusion_16x point 13-60 min
# (16x the other arms' gradient steps, 70 DDIM-sampled episodes); an ALOHA 70-episode evaluation
# at least 6-9 min a job (benchmarks/aloha_step.py).
set -euo pipefail
WORK=${1:-runs}
cd "$(dirname "$0")/.."
run() { echo "+ $*"; "$@"; }
BASE=$WORK/small
[ -f "$BASE/report.json" ] || run rpt-torchrl pipeline --preset small --out "$BASE" --quiet
# (a), success vs demos: RPT, scratch and ACT over 3 seeds x 70 layouts are in results/; the diffusion
# arm at the 16x budget its search chose, sampled with 10 DDIM steps (results/peer_search/pick/).
four_arms=(--arms rpt scratch act diffusion --diffusion-budget 16
           --diffusion-config sampler=ddim inference_steps=10 schedule=squaredcos)
for task in pick stack; do
  run python experiments/sample_complexity.py --base "$BASE" --work "$WORK/experiments/sample_complexity" \
      --task "$task" --demos 25 50 100 --seeds 0 1 2 --eval-episodes 70 --epochs 16 --temporal-ensemble 0.01 \
      --parallel 2 "${four_arms[@]}"
done
# Issue 19: the ALOHA benchmark (four arms x two tasks), 3 training seeds x 70 layouts an arm as in (a):
# RPT, scratch and ACT on both tasks first (an estimated 6 core-hours, from benchmarks/aloha_step.py and the
# Franka arms' step times), then the diffusion arm (its 16x budget is 80 000 steps a point on 50 400-step
# demos: about an hour a point), then pre-training across robots.
aloha=(--work "$WORK/experiments/aloha_benchmark" --demos 50 --seeds 0 1 2 --eval-episodes 70)
run python experiments/aloha_benchmark.py "${aloha[@]}" --arms rpt scratch act
run python experiments/aloha_benchmark.py "${aloha[@]}"
run python experiments/cross_robot.py --work "$WORK/experiments/cross_robot" --demos 10 25 50
