#!/usr/bin/env bash
# Times fresh revisitd processes starting on one database (one written by
# `revisit-index-bench --startup-only --write-only`), one after another. For each start it prints
# the seconds from exec to the "listening" line, the map's load as revisitd logs it ("... s in
# all"), the CPU seconds (user + system) used by then, VmRSS and VmHWM once it listens, and
# map_info's rerank.places (revisit map info --json). It warns when the log says a map holds
# rerank data this model cannot use. The first start is printed but not counted in the medians
# (on a new map it builds and saves the forest).
#
#   bench/revisitd_start.sh [-n STARTS] [-r REVISITD] [-c REVISIT_CLI] DB MODEL [MAP]
#
# Env REVISITD_ARGS: more revisitd flags (e.g. --no-rerank). GLIBC_TUNABLES is passed on:
# deploy/run.sh sets glibc.malloc.hugetlb=1, so use the same to compare with a deployed server.
# Used in docs/benchmarks.md, "A million re-ranked places".
set -euo pipefail
starts=3
revisitd=build/server/revisitd
cli=build/client/revisit
while getopts "n:r:c:" opt; do
  case $opt in
    n) starts=$OPTARG ;;
    r) revisitd=$OPTARG ;;
    c) cli=$OPTARG ;;
    *) exit 2 ;;
  esac
done
shift $((OPTIND - 1))
db=${1:?DB}
model=${2:?MODEL}
map=${3:-big}
log=$(mktemp /tmp/revisitd_start.XXXXXX)
trap 'rm -f "$log" "$log.info"' EXIT

median() { sort -g | awk '{a[NR] = $1} END {if (NR % 2) print a[(NR + 1) / 2]; else print (a[NR / 2] + a[NR / 2 + 1]) / 2}'; }

start_once() {  # prints: wall_s load_s cpu_s rss_mib hwm_mib rerank_places places state unusable
  : >"$log"
  local t0 pid port
  t0=$(date +%s.%N)
  # shellcheck disable=SC2086
  "$revisitd" --db "$db" --model "$model" --listen 127.0.0.1:0 --index-save-interval 0 ${REVISITD_ARGS:-} >"$log" 2>&1 &
  pid=$!
  until grep -q "listening on" "$log"; do
    if ! kill -0 "$pid" 2>/dev/null; then
      cat "$log" >&2
      echo "revisitd exited before listening" >&2
      exit 1
    fi
    sleep 0.02
  done
  local wall
  wall=$(printf "%.3f" "$(echo "$(date +%s.%N) - $t0" | bc)")
  local rss hwm cpu
  cpu=$(awk -v tck="$(getconf CLK_TCK)" '{printf "%.2f", ($14 + $15) / tck}' "/proc/$pid/stat")
  rss=$(awk '/^VmRSS/ {print int($2 / 1024)}' "/proc/$pid/status")
  hwm=$(awk '/^VmHWM/ {print int($2 / 1024)}' "/proc/$pid/status")
  port=$(grep -o "listening on [0-9.]*:[0-9]*" "$log" | head -1 | sed 's/.*://')
  "$cli" --server "127.0.0.1:$port" map info "$map" --json >"$log.info"
  kill -TERM "$pid"
  wait "$pid" || true
  local load
  load=$(grep -o "([0-9.]* s in all)" "$log" | head -1 | tr -d '()' | awk '{print $1}')
  [ -n "$load" ] || load=NA
  if grep -q "cannot use" "$log"; then
    grep "cannot use" "$log" >&2
    unusable=yes
  else
    unusable=no
  fi
  python3 - "$wall" "$load" "$rss" "$hwm" "$unusable" "$log.info" "$cpu" <<'EOF'
import json, sys
wall, load, rss, hwm, unusable, info, cpu = sys.argv[1:8]
j = json.load(open(info))
rr = j.get("rerank") or {}
idx = j.get("index") or {}
print(wall, load, cpu, rss, hwm, rr.get("places", "NA"), rr.get("bytes_per_place", "NA"), j.get("places", "NA"), idx.get("state", "NA").replace(" ", "_"), unusable)
EOF
}

echo "# $revisitd ${REVISITD_ARGS:-}on $db ($(du -m "$db" | cut -f1) MiB), model $model, GLIBC_TUNABLES=${GLIBC_TUNABLES:-}"
echo "# start wall_s load_s cpu_s rss_MiB hwm_MiB rerank.places rerank.bytes_per_place places index_state unusable_rerank"
first=$(start_once)
echo "first $first"
walls=() loads=() rsss=()
for i in $(seq 1 "$starts"); do
  r=$(start_once)
  echo "$i $r"
  read -r w l _ m _ <<<"$r"
  walls+=("$w") loads+=("$l") rsss+=("$m")
done
echo "median of $starts (the first start not counted): wall_s $(printf '%s\n' "${walls[@]}" | median) load_s $(printf '%s\n' "${loads[@]}" | median)" \
  "rss_MiB $(printf '%s\n' "${rsss[@]}" | median)"
