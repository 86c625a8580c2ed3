#!/bin/bash
# revisitd refuses a config file holding a key that names no option, naming the key and the
# nearest option, refuses a batch size out of range, and starts on deploy/revisitd.toml (every
# key of the example is known), with the engine's batch size (1 on XNNPACK, 16 on OpenCV dnn).
# Usage: tests/revisitd_config_test.sh REVISITD MODEL
set -u
revisitd=$1 model=$2
dir=$(mktemp -d)
trap 'kill "$pid" 2>/dev/null; rm -rf "$dir"' EXIT
pid=
fail() { echo "FAIL: $*"; exit 1; }

printf 'lisen = "127.0.0.1:0"\nlog-levle = "debug"\n' > "$dir/typos.toml"
"$revisitd" --config "$dir/typos.toml" --db "$dir/a.db" --model "$model" > "$dir/out" 2>&1
rc=$?
[ "$rc" = 2 ] || fail "a config with unknown keys exited $rc, expected 2: $(cat "$dir/out")"
grep -q "unknown key 'lisen'; did you mean 'listen'?" "$dir/out" || fail "lisen not named: $(cat "$dir/out")"
grep -q "unknown key 'log-levle'; did you mean 'log-level'?" "$dir/out" || fail "log-levle not named: $(cat "$dir/out")"
[ -e "$dir/a.db" ] && fail "the database was created before the config was refused"

printf '[server]\nlisten = "127.0.0.1:0"\n' > "$dir/section.toml"
"$revisitd" --config "$dir/section.toml" --db "$dir/a.db" --model "$model" > "$dir/out" 2>&1
rc=$?
[ "$rc" = 2 ] || fail "a config with a [server] section exited $rc, expected 2"
grep -q "unknown key 'server.listen'" "$dir/out" || fail "server.listen not named: $(cat "$dir/out")"

printf 'max-batch = -1\n' > "$dir/batch.toml"
"$revisitd" --config "$dir/batch.toml" --listen 127.0.0.1:0 --db "$dir/a.db" --model "$model" > "$dir/out" 2>&1
rc=$?
[ "$rc" != 0 ] || fail "max-batch = -1 was accepted: $(cat "$dir/out")"
grep -q -- "--max-batch: Value -1 not in range 0 to 1024" "$dir/out" || fail "the refusal of max-batch = -1: $(cat "$dir/out")"
[ -e "$dir/a.db" ] && fail "the database was created before max-batch = -1 was refused"

# The example config (on port 0 and a temporary database) is accepted and the server starts.
"$revisitd" --config "$(dirname "$0")/../deploy/revisitd.toml" --listen 127.0.0.1:0 --db "$dir/b.db" \
  --model "$model" --full-decode > "$dir/out" 2>&1 &
pid=$!
for _ in $(seq 1 300); do
  if grep -q "listening on" "$dir/out"; then
    grep -Eq "inference on XNNPACK: [0-9]+ workers, batches of 1,|inference on OpenCV dnn \([0-9]+ workers, batches of 16\)" \
      "$dir/out" || fail "the example config does not give the engine's batch size: $(grep inference "$dir/out")"
    echo PASS
    exit 0
  fi
  kill -0 "$pid" 2>/dev/null || fail "revisitd on deploy/revisitd.toml exited: $(cat "$dir/out")"
  sleep 0.1
done
fail "revisitd on deploy/revisitd.toml did not start in 30 s: $(cat "$dir/out")"
