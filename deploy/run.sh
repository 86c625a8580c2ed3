#!/usr/bin/env bash
# The main job: set up, build, and run revisitd with the shipped default model and an embedded
# SQLite database (data/revisit.db). Extra arguments go to revisitd (see `revisitd --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/build.sh
exec ./build/server/revisitd "$@"
