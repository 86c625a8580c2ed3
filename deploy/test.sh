#!/usr/bin/env bash
# Set up, build and run every test (ctest). Needs nothing outside the repository. The storage,
# replica and crash tests on PostgreSQL run against a private cluster that deploy/pg.sh starts
# for the run and stops at its end.
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/build.sh
REVISIT_REQUIRE_POSTGRES=1 ./deploy/pg.sh run -- ctest --test-dir build --output-on-failure -j2
