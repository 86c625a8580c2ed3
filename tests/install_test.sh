#!/usr/bin/env bash
# Install test: `cmake --install` into a temporary prefix, build client/example against the
# installed CMake package (find_package(Revisit), revisit::client), start the installed revisitd
# from outside the source tree (so it must find the installed model in share/revisit/models) and
# let the example talk to it.
# Usage: tests/install_test.sh BUILD_DIR
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
build="$(cd "${1:?usage: $0 BUILD_DIR}" && pwd)"
tmp="$(mktemp -d)"
server=""
cleanup() { [ -n "$server" ] && kill "$server" 2>/dev/null; wait 2>/dev/null; rm -rf "$tmp"; }
trap cleanup EXIT
cmake --install "$build" --prefix "$tmp/prefix" >"$tmp/install.log"
for f in bin/revisitd bin/revisit share/revisit/models/default.onnx share/revisit/models/default.json \
         include/revisit/client/revisit_client.h lib/cmake/Revisit/RevisitConfig.cmake \
         lib/systemd/system/revisitd.service lib/sysusers.d/revisit.conf etc/revisit/revisitd.toml; do
  [ -e "$tmp/prefix/$f" ] || { echo "not installed: $f" >&2; exit 1; }
done
# The systemd unit names the installed binary and config, and systemd accepts it.
grep -q "^ExecStart=$tmp/prefix/bin/revisitd --config $tmp/prefix/etc/revisit/revisitd.toml " \
  "$tmp/prefix/lib/systemd/system/revisitd.service"
if command -v systemd-analyze >/dev/null; then
  systemd-analyze verify "$tmp/prefix/lib/systemd/system/revisitd.service"
  echo "systemd-analyze verify: ok"
else
  echo "systemd-analyze not here: unit not verified"
fi
# A distribution's layout: DESTDIR with --prefix /usr puts the config in /etc/revisit (not
# /usr/etc), the unit in /usr/lib/systemd/system, and the unit names those installed paths.
check_layout() {  # PREFIX CONFIG_DIR
  local prefix=$1 config=$2 dest="$tmp/dest$(tr / _ <<<"$1")"
  DESTDIR="$dest" cmake --install "$build" --prefix "$prefix" >"$tmp/install-dest.log"
  local unit="$dest$prefix/lib/systemd/system/revisitd.service"
  for f in "$prefix/bin/revisitd" "$config/revisitd.toml" "$prefix/lib/systemd/system/revisitd.service" \
           "$prefix/lib/sysusers.d/revisit.conf" "$prefix/share/revisit/models/default.onnx"; do
    [ -e "$dest$f" ] || { echo "--prefix $prefix: not installed: $f" >&2; exit 1; }
  done
  [ ! -e "$dest$prefix/etc" ] || { echo "--prefix $prefix: installed $prefix/etc" >&2; exit 1; }
  grep -q "^ExecStart=$prefix/bin/revisitd --config $config/revisitd.toml " "$unit" ||
    { echo "--prefix $prefix: unit's ExecStart: $(grep ExecStart "$unit")" >&2; exit 1; }
  local doc
  doc="$(sed -n 's|^Documentation=file://||p' "$unit")"
  [ -e "$dest$doc" ] || { echo "--prefix $prefix: unit's Documentation $doc not installed" >&2; exit 1; }
  echo "--prefix $prefix: config in $config, unit names it: ok"
}
check_layout /usr /etc/revisit
check_layout /opt/revisit /etc/opt/revisit
# The installed client is JSON-free: no nlohmann in its headers or its package's dependencies.
if grep -rl nlohmann "$tmp/prefix/include/revisit" "$tmp/prefix/lib/cmake/Revisit"; then
  echo "the installed client headers or package name nlohmann (above)" >&2
  exit 1
fi
cmake -S "$root/client/example" -B "$tmp/example" -DCMAKE_PREFIX_PATH="$tmp/prefix" >"$tmp/example.log"
cmake --build "$tmp/example" >>"$tmp/example.log" || { cat "$tmp/example.log" >&2; exit 1; }
cd "$tmp"  # not the source tree: the model must come from the prefix
# With the installed configuration, as the service starts it (the command line wins over it).
"$tmp/prefix/bin/revisitd" --config "$tmp/prefix/etc/revisit/revisitd.toml" --listen 127.0.0.1:0 \
  --db "$tmp/db/revisit.db" >"$tmp/server.log" 2>&1 &
server=$!
port=""
for _ in $(seq 1 100); do
  port="$(sed -n 's/.*listening on 127.0.0.1:\([0-9]*\).*/\1/p' "$tmp/server.log")"
  [ -n "$port" ] && break
  kill -0 "$server" 2>/dev/null || { cat "$tmp/server.log" >&2; exit 1; }
  sleep 0.1
done
[ -n "$port" ] || { echo "revisitd did not start" >&2; cat "$tmp/server.log" >&2; exit 1; }
out="$("$tmp/example/revisit-hello" 127.0.0.1 "$port")"
echo "$out"
grep -q '^server revisitd ' <<<"$out"
grep -q ', dim 128,' <<<"$out"
grep -q '^0 maps$' <<<"$out"  # a fresh database has no maps
echo "install test passed"
