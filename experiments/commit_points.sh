#!/usr/bin/env bash
# Commits every finished experiment point as it lands, one commit a point, so that a lost work
# directory (machines are not kept between sessions) loses no finished point; run it beside
# run_peers.sh, which restores the committed points:
#
#   setsid nice -n 19 bash experiments/commit_points.sh [SECONDS] > commit_points.log 2>&1 &
#
# A point is results/<experiment>/<task>/points/<run>/ with its results.json; the message names
# the experiment, the task, the run, its successes and the encoder build it read. SECONDS between
# scans: 60 by default; 0 scans once and exits (a last sweep before stopping).
set -uo pipefail
cd "$(dirname "$0")/.."
every=${1:-60}
while true; do
  for point in results/*/*/points/*/; do
    [ -f "$point/results.json" ] || continue
    [ -n "$(git status --porcelain -- "$point")" ] || continue
    experiment=$(echo "$point" | cut -d/ -f2); task=$(echo "$point" | cut -d/ -f3); run=$(basename "$point")
    said=$(python -c "import json, sys; r = json.load(open(sys.argv[1]))
print(f\"{r.get('successes', '?')}/{r.get('episodes', '?')}; build {(r.get('encoder') or {}).get('sha256', '?')[:8]}\")" \
      "$point/results.json")
    git add -- "$point" && git commit -q -m "$experiment/$task: $run ($said)" -- "$point"
  done
  [ "$every" -gt 0 ] || exit 0
  sleep "$every"
done
