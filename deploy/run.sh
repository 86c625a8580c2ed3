#!/usr/bin/env bash
# The main job: set up, build, and run revisitd with the shipped default model and an embedded
# SQLite database (data/revisit.db). Extra arguments go to revisitd (see `revisitd --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/build.sh
# glibc's malloc on transparent huge pages: a map of a million places loads about a sixth faster
# (fewer page faults; docs/benchmarks.md). Harmless where THP is off.
export GLIBC_TUNABLES="${GLIBC_TUNABLES:-glibc.malloc.hugetlb=1}"
exec ./build/server/revisitd "$@"
