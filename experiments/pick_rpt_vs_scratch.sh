#!/usr/bin/env bash
# RPT-pretrained vs from-scratch fine-tuning on pick, on this CPU (issue 6's small real run).
#
#   experiments/pick_rpt_vs_scratch.sh [WORK_DIR] [RESULTS_DIR]
#
# Stages (each skipped if its output exists, so the script resumes):
#   collect   120 pick + 100 bin_pick expert episodes, 3 cameras at 64 px
#   vision    in-domain MAE ViT on those frames (rpt-torchrl pretrain-vision)
#   encode    latents of every frame, written once
#   pretrain  masked sensorimotor pre-training on pick + bin_pick
#   finetune  the first 100 pick demos: RPT init vs scratch, same trunk, same settings
#   evaluate  50 unseen pick layouts each (seeds 1000000..1000049), 95% Wilson intervals
set -euo pipefail
WORK=${1:-runs/pick_rpt_vs_scratch}
RESULTS=${2:-results/pick_rpt_vs_scratch}
EPOCHS_PRE=${EPOCHS_PRE:-20}
EPOCHS_FT=${EPOCHS_FT:-20}
CONFIG=${CONFIG:-"context_length=16"}
mkdir -p "$WORK" "$RESULTS"
run() { echo "+ $*"; "$@"; }

[ -f "$WORK/data/pick/meta.json" ] || run rpt-torchrl collect --task pick --episodes 120 --image-size 64 --seed 0 --out "$WORK/data/pick" --quiet
[ -f "$WORK/data/bin_pick/meta.json" ] || run rpt-torchrl collect --task bin_pick --episodes 100 --image-size 64 --seed 100000 --out "$WORK/data/bin_pick" --quiet
[ -f "$WORK/vision/encoder.pt" ] || run rpt-torchrl pretrain-vision --data "$WORK/data/pick" "$WORK/data/bin_pick" --out "$WORK/vision/encoder.pt" --quiet
for task in pick bin_pick; do
  [ -f "$WORK/encoded/$task/meta.json" ] || run rpt-torchrl encode --data "$WORK/data/$task" --encoder "$WORK/vision/encoder.pt" --out "$WORK/encoded/$task" --quiet
done
[ -f "$WORK/pretrain/summary.json" ] || run rpt-torchrl pretrain --data "$WORK/encoded/pick" "$WORK/encoded/bin_pick" --out "$WORK/pretrain" --epochs "$EPOCHS_PRE" --config $CONFIG --quiet $([ -f "$WORK/pretrain/checkpoint.pt" ] && echo --resume)
[ -f "$WORK/ft_rpt/summary.json" ] || run rpt-torchrl finetune --data "$WORK/encoded/pick" --init "$WORK/pretrain" --episodes 100 --epochs "$EPOCHS_FT" --out "$WORK/ft_rpt" --quiet $([ -f "$WORK/ft_rpt/checkpoint.pt" ] && echo --resume)
[ -f "$WORK/ft_scratch/summary.json" ] || run rpt-torchrl finetune --data "$WORK/encoded/pick" --init scratch --config $CONFIG --episodes 100 --epochs "$EPOCHS_FT" --out "$WORK/ft_scratch" --quiet $([ -f "$WORK/ft_scratch/checkpoint.pt" ] && echo --resume)
for init in rpt scratch; do
  [ -f "$WORK/eval_$init/results.json" ] || run rpt-torchrl evaluate --policy "$WORK/ft_$init" --task pick --episodes 50 --workers 2 --video 2 --out "$WORK/eval_$init" --quiet
done
python - "$WORK" "$RESULTS" <<'PY'
import json, pathlib, shutil, sys
work, results = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
rows = []
for init in ("rpt", "scratch"):
    r = json.loads((work / f"eval_{init}" / "results.json").read_text())
    s = json.loads((work / f"ft_{init}" / "summary.json").read_text())
    rows.append((init, r["successes"], r["episodes"], r["success_rate"], *r["ci95"], s["validation"]["bc_loss"] if s["validation"] else float("nan")))
    shutil.copy(work / f"eval_{init}" / "results.json", results / f"eval_{init}.json")
    shutil.copy(work / f"ft_{init}" / "curves.png", results / f"finetune_{init}.png")
pre = json.loads((work / "pretrain" / "summary.json").read_text())
shutil.copy(work / "pretrain" / "curves.png", results / "pretrain.png")
lines = ["| init | success | rate | 95% CI | val BC loss |", "| --- | --- | --- | --- | --- |"]
lines += [f"| {i} | {k}/{n} | {p:.1%} | {lo:.1%}–{hi:.1%} | {v:.4f} |" for i, k, n, p, lo, hi, v in rows]
val = pre["validation"]
text = "\n".join(lines) + (f"\n\nPre-training validation masked loss {val['masked_loss']:.4f} vs {val['mean_baseline']:.4f} "
                           f"predicting the mean ({pre['step']} steps, {pre['elapsed_s']:.0f} s).\n")
(results / "table.md").write_text(text)
print(text)
PY
