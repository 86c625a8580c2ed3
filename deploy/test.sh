#!/usr/bin/env bash
# Set up, build and run every test (ctest). Needs nothing outside the repository.
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/build.sh
ctest --test-dir build --output-on-failure -j2
