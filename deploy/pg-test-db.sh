#!/usr/bin/env bash
# pg-test-db.sh VAR -- COMMAND...: runs COMMAND with VAR set to the URI of a fresh database on the
# test cluster (REVISIT_TEST_POSTGRES, from deploy/pg.sh run), and drops the database after.
# Without a cluster it exits 77 (ctest: skipped), or fails when REVISIT_REQUIRE_POSTGRES=1.
set -euo pipefail
var="$1"; shift
[ "${1:-}" = "--" ] && shift
if [ -z "${REVISIT_TEST_POSTGRES:-}" ]; then
  [ "${REVISIT_REQUIRE_POSTGRES:-}" = "1" ] && { echo "pg-test-db.sh: REVISIT_TEST_POSTGRES is not set" >&2; exit 1; }
  echo "pg-test-db.sh: no PostgreSQL cluster; skipped (run under deploy/pg.sh run -- ...)" >&2
  exit 77
fi
name="revisit_cmd_$$_$RANDOM"
psql -q -v ON_ERROR_STOP=1 "$REVISIT_TEST_POSTGRES" -c "CREATE DATABASE $name" >/dev/null
trap 'psql -q "$REVISIT_TEST_POSTGRES" -c "DROP DATABASE IF EXISTS $name WITH (FORCE)" >/dev/null 2>&1 || true' EXIT
uri="${REVISIT_TEST_POSTGRES%/*}/$name"
env "$var=$uri" "$@"
