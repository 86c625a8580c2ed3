#!/usr/bin/env bash
# Scores methods on the four held-out development pairings of ../shared/datasets (the frames
# the shipped model never trained on: Gardens Point 70-99, Nordland files 2000-2499) and
# writes one report per pairing under OUT_DIR (default runs/dev). This produced docs/evaluation.md's
# development-split table.
#
# Usage: eval/dev_split.sh PATH/TO/revisit-eval [OUT_DIR] [-- extra revisit-eval args]
# Default methods: shipped, pixels, SqueezeNet fire5 and MobileNet v2 block 9 (t120) generic
# features from ../shared/models. Extra args (e.g. --method untrained=model:PATH) are appended.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
eval_bin="${1:?usage: $0 PATH/TO/revisit-eval [OUT_DIR] [-- args]}"
shift
out="runs/dev"
if [ $# -gt 0 ] && [ "$1" != "--" ]; then out="$1"; shift; fi
[ $# -gt 0 ] && [ "$1" = "--" ] && shift
data="${REVISIT_DATASETS:-$root/../shared/datasets}"
models="${REVISIT_MODELS:-$root/../shared/models}"
methods=(--method shipped --method pixels
  --method "squeezenet_fire5=imagenet:$models/squeezenet_v1.0/squeezenet_v1.0.caffemodel:fire5/concat"
  --method "mobilenetv2_t120=imagenet:$models/mobilenet_v2_1.0/mobilenet_v2_1.0.onnx:onnx_node!t120")
gp="$data/gardens_point"
pairs=(
  "gp_day_left-night_right $gp/day_left $gp/night_right 70:100 2"
  "gp_day_right-night_right $gp/day_right $gp/night_right 70:100 2"
  "gp_day_left-day_right $gp/day_left $gp/day_right 70:100 2"
  "nordland_summer-winter $data/nordland/summer $data/nordland/winter 2000:2500 1"
)
extra=("$@")
for p in "${pairs[@]}"; do
  read -r name ref qry range tol <<<"$p"
  echo "== $name" >&2
  "$eval_bin" --reference "$ref" --query "$qry" --range "$range" --tolerance "$tol" --out "$out/$name" \
    "${methods[@]}" "${extra[@]}"
done
