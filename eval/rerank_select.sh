#!/usr/bin/env bash
# Chooses the second stage of re-ranked search (index/rerank.h) with environments left out: scores
# the shipped model's shortlist re-ranked by each candidate tensor of the same forward pass, at
# each shortlist length and weight, on Gardens Point (all 100 frames, three pairings), Nordland
# (held-out files 2000-2499) and the AMOS webcams (revisit-amos-split: well-lit references, dark
# queries; not trained on by the model it was run with, the previous default). Then, for each environment, it picks the setting with the best mean
# R@1 over the other two and reports that setting on the one left out (eval/loeo_table.py).
#
# Usage: eval/rerank_select.sh BUILD_DIR [OUT_DIR]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
build="${1:?usage: $0 BUILD_DIR [OUT_DIR]}"
out="${2:-runs/rerank_select}"
data="${REVISIT_DATASETS:-$root/../shared/datasets}"
model="${MODEL:-$root/models/default.onnx}"
mkdir -p "$out"
"$build/eval/revisit-amos-split" "$data/amos_webcams" "$out/amos" >&2
methods=(--method "first=model:$model")
reranks=()
for tensor in ${TENSORS:-t126 revisit_l2}; do
  methods+=(--method "$tensor=imagenet:$model:onnx_node!$tensor")
  for n in ${SHORTLISTS:-20 50}; do
    for w in ${WEIGHTS:-0.3 0.5 0.6 0.7 0.8 0.9 1}; do reranks+=(--rerank "$tensor/$n/$w=first+$tensor:$n:$w"); done
  done
done
gp="$data/gardens_point"
run() {  # NAME ENV REFERENCE QUERY [args]: PAIRING ENVIRONMENT ...
  local name=$1 env=$2 ref=$3 qry=$4
  shift 4
  echo "== $name" >&2
  "$build/eval/revisit-eval" --reference "$ref" --query "$qry" --out "$out/$name" --no-plots "${methods[@]}" \
    "${reranks[@]}" "$@" >/dev/null
  echo "$env $name $out/$name/metrics.json" >>"$out/runs.txt"
}
: >"$out/runs.txt"
run gp_day_left-night_right gardens_point "$gp/day_left" "$gp/night_right" --tolerance 2
run gp_day_right-night_right gardens_point "$gp/day_right" "$gp/night_right" --tolerance 2
run gp_day_left-day_right gardens_point "$gp/day_left" "$gp/day_right" --tolerance 2
run nordland_summer-winter nordland "$data/nordland/summer" "$data/nordland/winter" --range 2000:2500 --tolerance 1
run amos_day-night amos "$out/amos/reference" "$out/amos/query" \
  --gt-poses "$out/amos/reference.csv" "$out/amos/query.csv" --radius 0.5
python3 "$root/eval/loeo_table.py" --choose "$out/runs.txt"
