#!/usr/bin/env bash
# Issue 28 item 5's table (docs/benchmarks.md, "Many robots at once"): revisitd at its defaults (or
# with the -s flags) on
# a fresh SQLite database in OUT, and revisit-load on the same machine, 80% queries and 20%
# uploads of Gardens Point day_left's 960x540 JPEGs at 5 Hz per robot, 20 s per row:
#   - map `campus` (day_left's 100 places): 16, 32 and 64 robots at random phases, then 64 in phase;
#   - map `region` (the same 100, Nordland summer and winter, the AMOS webcams): 32 and 64 robots.
# Each row's JSON is written to OUT.
#
#   bench/many_robots.sh [-b BUILD] [-s REVISITD_FLAG]... DATASETS OUT      (DATASETS: ../shared/datasets)
# -s adds a flag to revisitd's command line (e.g. -s --max-batch=16, to compare a setting).
set -euo pipefail
build=build
server_flags=()
while getopts "b:s:" opt; do
  case $opt in
    b) build=$OPTARG ;;
    s) server_flags+=("$OPTARG") ;;
    *) exit 2 ;;
  esac
done
shift $((OPTIND - 1))
data=${1:?DATASETS}
out=${2:?OUT}
addr=127.0.0.1:7980
mkdir -p "$out"
rm -f "$out"/db.sqlite*
"$build/server/revisitd" --db "$out/db.sqlite" --listen "$addr" ${server_flags[@]+"${server_flags[@]}"} >"$out/server.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
up=
for _ in $(seq 50); do
  "$build/client/revisit" --server "$addr" map list >/dev/null 2>&1 && { up=1; break; }
  kill -0 "$server" 2>/dev/null || break
  sleep 0.2
done
if [ -z "$up" ]; then
  echo "revisitd did not start:" >&2
  cat "$out/server.log" >&2
  exit 1
fi
load() {  # LABEL MAP ROBOTS [FLAGS...]
  local label=$1 map=$2 robots=$3
  shift 3
  "$build/bench/revisit-load" --server "$addr" --map "$map" --images "$data/gardens_point/day_left" \
    --robots "$robots" --rate 5 --duration 20 --json "$out/$label.json" "$@" | sed "s/^/$label: /"
}
load campus_16 campus 16
load campus_32 campus 32
load campus_64 campus 64
load campus_64_in_phase campus 64 --in-phase
cli=("$build/client/revisit" --server "$addr")
"${cli[@]}" map create region >/dev/null
"${cli[@]}" upload --map region --traversal gp "$data/gardens_point/day_left" --quiet
"${cli[@]}" upload --map region --traversal summer "$data/nordland/summer" --quiet
"${cli[@]}" upload --map region --traversal winter "$data/nordland/winter" --quiet
for cam in "$data"/amos_webcams/*/; do
  "${cli[@]}" upload --map region --traversal "amos$(basename "$cam")" "$cam" --quiet
done
"${cli[@]}" map info region | head -1
load region_32 region 32
load region_64 region 64
