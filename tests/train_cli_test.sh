#!/bin/bash
# revisit-train's command line: its defaults are the shipped model's settings (models/default.json),
# --out defaults to a new file and an existing one is refused without --force, --version works.
# Usage: tests/train_cli_test.sh REVISIT_TRAIN SOURCE_DIR
set -u
train=$1 src=$2
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
fail() { echo "FAIL: $*"; exit 1; }

"$train" --version | grep -qx '[0-9]*\.[0-9]*\.[0-9]*' || fail "--version: $("$train" --version 2>&1)"
# --help's defaults against the shipped model's sidecar.
"$train" --help > "$dir/help" || fail "--help failed"
python3 - "$dir/help" "$src/models/default.json" <<'PY' || fail "defaults differ from models/default.json"
import json, re, sys
help_text = open(sys.argv[1]).read()
def default(flag):
    m = re.search(r"^\s*" + re.escape(flag) + r" [A-Z]+(?::[^=\n]*)?=(\S+)", help_text, re.M)
    if not m: sys.exit(f"no default shown for {flag}")
    return m.group(1)
side = json.load(open(sys.argv[2]))
t, r = side["training"], side["rerank"]
want = {"--trunk-layer": t["trunk_layer"], "--trunk-pool": "x".join(map(str, t["trunk_pool"])),
        "--whiten": t["whiten"], "--pca-dims": t["pca_dims"], "--iterations": t["iterations"],
        "--batch": t["batch_triplets"], "--lr": t["lr"], "--optimizer": t["optimizer"], "--seed": t["seed"],
        "--margin": t["margin"], "--weight-decay": t["weight_decay"], "--rerank-layer": r["layer"],
        "--rerank-shortlist": r["shortlist"], "--rerank-weight": r["weight"], "--dim": side["output"]["dim"],
        "--out": "revisit-model.onnx"}
bad = []
for flag, value in want.items():
    got = default(flag)
    same = abs(float(got) - float(value)) <= 1e-6 * max(1, abs(float(value))) \
        if isinstance(value, (int, float)) else got == str(value)
    if not same: bad.append(f"{flag}: {got}, shipped {value}")
if "(the default)" not in re.search(r"--keep-best .*", help_text).group(0) or not t["keep_best"]:
    bad.append("--keep-best is not the default")
if bad: sys.exit("\n".join(bad))
PY

# An existing --out (or its sidecar) is refused before any work, and left as it was.
cd "$dir"
echo shipped > revisit-model.onnx
"$train" --data "$src/train/data/shipped.json" --trunk-onnx "$src/models/default.onnx" > out 2>&1
rc=$?
[ "$rc" = 2 ] || fail "an existing revisit-model.onnx: exit $rc, expected 2: $(cat out)"
grep -q "revisit-model.onnx exists; give another --out, or --force" out || fail "message: $(cat out)"
[ "$(cat revisit-model.onnx)" = shipped ] || fail "revisit-model.onnx was changed"
echo x > other.json
"$train" --data "$src/train/data/shipped.json" --trunk-onnx "$src/models/default.onnx" --out other.onnx > out 2>&1
[ $? = 2 ] && grep -q "other.json exists" out || fail "an existing sidecar was not refused: $(cat out)"
# A missing trunk is named with the flag to give.
"$train" --data "$src/train/data/shipped.json" --trunk-onnx "$dir/none.onnx" --out new.onnx > out 2>&1
[ $? = 2 ] && grep -q "none.onnx not found: give --trunk-onnx" out || fail "missing trunk: $(cat out)"
echo PASS
