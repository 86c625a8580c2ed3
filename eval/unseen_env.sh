#!/usr/bin/env bash
# The unseen-environment check of docs/model.md ("On an environment it was not trained on"): trains a
# model with the previous default's settings (block 10 tuned; eval/loeo.sh is the protocol that chose the current one) on Nordland only (train/data/nordland_only.json), then scores
# it with revisit-eval on all 100 Gardens Point frames (a campus walk the model never saw: other
# camera, city instead of railway, day/night instead of summer/winter) against generic
# MobileNet v2 block-9 features. One report per pairing under OUT_DIR.
#
# Usage: [TRUNK_POOL=1x1] [TUNE_FROM=] eval/unseen_env.sh BUILD_DIR [OUT_DIR] [-- extra revisit-train args]
# (TRUNK_POOL: the --trunk-pool to train with, default 1x2; TUNE_FROM: the --tune-from tensor,
# default onnx_node!t120, empty for a frozen trunk: the previous default's settings by default)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
build="${1:?usage: $0 BUILD_DIR [OUT_DIR] [-- extra revisit-train args]}"
shift
out="runs/unseen_env"
if [ $# -gt 0 ] && [ "$1" != "--" ]; then out="$1"; shift; fi
[ $# -gt 0 ] && [ "$1" = "--" ] && shift
data="${REVISIT_DATASETS:-$root/../shared/datasets}"
models="${REVISIT_MODELS:-$root/../shared/models}"
mkdir -p "$out"
tune=()
[ -n "${TUNE_FROM-onnx_node!t120}" ] && tune=(--tune-from "${TUNE_FROM-onnx_node!t120}" --trunk-lr-mult 0.1)
"$build/train/revisit-train" --data "$root/train/data/nordland_only.json" \
  --trunk-onnx "$models/mobilenet_v2_1.0/mobilenet_v2_1.0.onnx" --trunk-layer 'onnx_node!t126' --trunk-pool "${TRUNK_POOL:-1x2}" \
  --pca-dims 256 --whiten 0.25 --iterations 2000 --batch 32 --optimizer adam --lr 1e-4 --val-every 250 --keep-best \
  --seed 1 --threads 1 "${tune[@]}" --run-dir "$out/run" --out "$out/nordland_only.onnx" "$@"
gp="$data/gardens_point"
for pair in "day_left night_right" "day_right night_right" "day_left day_right"; do
  read -r ref qry <<<"$pair"
  echo "== gardens_point $ref->$qry (all 100 frames, unseen)" >&2
  "$build/eval/revisit-eval" --reference "$gp/$ref" --query "$gp/$qry" --range 0:100 --tolerance 2 \
    --out "$out/gp_$ref-$qry" --method "nordland_only=model:$out/nordland_only.onnx" \
    --method "mobilenetv2_t120=imagenet:$models/mobilenet_v2_1.0/mobilenet_v2_1.0.onnx:onnx_node!t120"
done
