#!/usr/bin/env bash
# Leave-one-environment-out scoring of one training setting (docs/model.md, "Chosen with
# environments left out"). For each environment E of Gardens Point, Nordland and the AMOS webcams,
# trains a model with the setting on the other two (train/data/loeo/no_E.json) and scores it with
# revisit-eval on E alone: Gardens Point's three pairings on all 100 frames, Nordland summer ->
# winter on files 2000-2499, the webcams' well-lit references against their dark frames (all 17
# cameras, revisit-amos-split). Each model is scored single-stage (LABEL), by its own block-10
# features alone (LABEL/block10, exhaustive) and re-ranked by them as revisitd re-ranks
# (LABEL/SHORTLIST/WEIGHT for shortlists 50 and 100 and weights 0.5 to 1); on Gardens Point and
# Nordland also as sequences of 5 frames (LABEL+seq5, LABEL/block10+seq5; a webcam's frames are
# not a route). Appends
# "ENV PAIRING metrics.json" lines to OUT/runs.txt for eval/loeo_table.py.
#
# Usage: eval/loeo.sh BUILD_DIR LABEL [-- revisit-train args of the setting]
# Environment: OUT (default runs/loeo), ENVS (default "gardens_point nordland amos"), CONFIGS (the
# folder of no_ENV.json data configs, default train/data/loeo; train/data/loeo_without_webcams
# trains on the remaining route(s) without the webcams, a data-mix check), TRUNK
# (MobileNet v2 ONNX, default ../shared/models/mobilenet_v2_1.0/mobilenet_v2_1.0.onnx).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
build="${1:?usage: $0 BUILD_DIR LABEL [-- revisit-train args]}"
label="${2:?usage: $0 BUILD_DIR LABEL [-- revisit-train args]}"
shift 2
[ $# -gt 0 ] && [ "$1" = "--" ] && shift
out="${OUT:-runs/loeo}"
data="${REVISIT_DATASETS:-$root/../shared/datasets}"
trunk="${TRUNK:-$root/../shared/models/mobilenet_v2_1.0/mobilenet_v2_1.0.onnx}"
mkdir -p "$out/$label"
# The webcam route the configs name (runs/amos, relative to the repository) and the eval split.
if [ ! -f "$root/runs/amos/day.csv" ]; then
  "$build/eval/revisit-amos-split" "$data/amos_webcams" "$root/runs/amos" --train 12 >&2
fi
for env in ${ENVS:-gardens_point nordland amos}; do
  model="$out/$label/no_$env.onnx"
  if [ ! -f "$model" ]; then
    echo "== $label: training without $env" >&2
    "$build/train/revisit-train" --data "${CONFIGS:-$root/train/data/loeo}/no_$env.json" --trunk-onnx "$trunk" \
      --seed 1 --threads 1 --run-dir "$out/$label/run_no_$env" --out "$model" "$@" >"$out/$label/train_no_$env.log" 2>&1
  fi
  methods=(--method "$label=model:$model" --method "$label/block10=imagenet:$model:onnx_node!t126")
  for n in 50 100; do
    for w in 0.5 0.7 0.8 0.9 1; do methods+=(--rerank "$label/$n/$w=$label+$label/block10:$n:$w"); done
  done
  score() {  # PAIRING REFERENCE QUERY [args]
    local pairing=$1 ref=$2 qry=$3
    shift 3
    "$build/eval/revisit-eval" --reference "$ref" --query "$qry" --out "$out/$label/$pairing" --no-plots \
      "${methods[@]}" "$@" >/dev/null 2>"$out/$label/$pairing.log"
    echo "$env $pairing $out/$label/$pairing/metrics.json" >>"$out/runs.txt"
  }
  case $env in
    gardens_point)
      gp="$data/gardens_point"
      score gp_day_left-night_right "$gp/day_left" "$gp/night_right" --tolerance 2 --sequence 5
      score gp_day_right-night_right "$gp/day_right" "$gp/night_right" --tolerance 2 --sequence 5
      score gp_day_left-day_right "$gp/day_left" "$gp/day_right" --tolerance 2 --sequence 5
      ;;
    nordland)
      score nordland_summer-winter "$data/nordland/summer" "$data/nordland/winter" --range 2000:2500 --tolerance 1 \
        --sequence 5
      ;;
    amos)
      score amos_day-night "$root/runs/amos/reference" "$root/runs/amos/query" \
        --gt-poses "$root/runs/amos/reference.csv" "$root/runs/amos/query.csv" --radius 0.5
      ;;
  esac
done
