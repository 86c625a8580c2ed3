#!/usr/bin/env bash
# Quality gate (run by ctest as eval_quality_gate): scores the shipped model (single-stage and
# re-ranked as revisitd searches by default) on fixed
# development pairings of ../shared/datasets and fails when a metric drops below the minimum
# recorded in eval/quality/*.json. Exits 77 (ctest: skipped) when the datasets are absent,
# so a fresh clone without ../shared still passes.
#
# Usage: eval/quality_check.sh PATH/TO/revisit-eval [OUT_DIR]
# Updating the minimums when a better model lands: run this script, read the measured values
# from OUT_DIR/*/metrics.json, and write each new minimum (measured value minus the margin
# stated in the JSON file) together with the measured value into eval/quality/*.json.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
eval_bin="${1:?usage: $0 PATH/TO/revisit-eval [OUT_DIR]}"
out="${2:-$(mktemp -d)}"
data="${REVISIT_DATASETS:-$root/../shared/datasets}"
if [ ! -d "$data/gardens_point" ] || [ ! -d "$data/nordland" ]; then
  echo "quality gate skipped: no datasets at $data"
  exit 77
fi
cd "$root"
# Held-out frames of the shipped model's training data (train/data/shipped.json trains on
# Gardens Point 0-69 and Nordland 0-1999): the pairings are never trained on.
"$eval_bin" --reference "$data/gardens_point/day_right" --query "$data/gardens_point/night_right" \
  --range 70:100 --tolerance 2 --method shipped --method reranked --no-plots --out "$out/gardens_point" \
  --check eval/quality/gardens_point_day_right_night_right.json
"$eval_bin" --reference "$data/nordland/summer" --query "$data/nordland/winter" \
  --range 2000:2500 --tolerance 1 --method shipped --method reranked --no-plots --out "$out/nordland" \
  --check eval/quality/nordland_summer_winter.json
echo "quality gate passed; metrics in $out"
