#!/usr/bin/env bash
# A private PostgreSQL 15 cluster for development and tests: initdb in a folder of its own, run
# by an unprivileged user (PostgreSQL refuses root: as root, the cluster runs as the 'postgres'
# user the Debian package makes), on a free loopback port, with superuser 'revisit' and trust
# authentication on 127.0.0.1 and its own socket folder: any local user of this machine can
# connect as it. For development and tests only, never for production (README, "Several
# replicas on PostgreSQL").
#
#   deploy/pg.sh run [DIR] -- COMMAND...   starts a cluster, runs COMMAND with REVISIT_TEST_POSTGRES
#                                          (and PGHOST/PGPORT/PGUSER) set, stops it at exit
#   deploy/pg.sh start DIR                 starts one in DIR (again on the same port) and prints its URI
#   deploy/pg.sh stop DIR                  stops it (fast shutdown; start starts it again)
#   deploy/pg.sh finish DIR                stops it for good (removes its socket folder too)
#   deploy/pg.sh uri DIR                   prints the URI of the cluster in DIR
set -euo pipefail

BIN="${PG_BIN:-/usr/lib/postgresql/15/bin}"
die() { echo "pg.sh: $*" >&2; exit 1; }
[ -x "$BIN/initdb" ] || die "no PostgreSQL 15 server in $BIN (deploy/setup.sh installs postgresql-15)"

as_owner() {
  if [ "$(id -u)" -eq 0 ]; then runuser -u "$PG_USER" -- "$@"; else "$@"; fi
}
PG_USER="${PG_USER:-postgres}"
if [ "$(id -u)" -eq 0 ]; then
  id "$PG_USER" >/dev/null 2>&1 || die "user '$PG_USER' is missing (the postgresql package makes it; or set PG_USER)"
fi

free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

uri_of() { echo "postgresql://revisit@127.0.0.1:$(cat "$1/port")/postgres"; }

start() {
  local dir="$1"
  mkdir -p "$dir"
  dir="$(cd "$dir" && pwd)"
  [ "$(id -u)" -eq 0 ] && chown "$PG_USER" "$dir"
  if [ ! -f "$dir/data/PG_VERSION" ]; then
    as_owner "$BIN/initdb" -D "$dir/data" -U revisit --auth=trust -E UTF8 --locale=C.UTF-8 >"$dir/initdb.log" 2>&1 ||
      { cat "$dir/initdb.log" >&2; die "initdb failed"; }
  fi
  local port
  if [ -f "$dir/port" ]; then port="$(cat "$dir/port")"; else port="$(free_port)"; fi  # a restart keeps its port
  echo "$port" >"$dir/port"
  # The socket's path must stay under 108 bytes: a short folder of its own in /tmp.
  local sock
  if [ -f "$dir/sockdir" ] && [ -d "$(cat "$dir/sockdir")" ]; then sock="$(cat "$dir/sockdir")"; else
    sock="$(mktemp -d /tmp/rvpg.XXXXXX)"
    echo "$sock" >"$dir/sockdir"
  fi
  [ "$(id -u)" -eq 0 ] && chown "$PG_USER" "$sock"
  as_owner "$BIN/pg_ctl" -D "$dir/data" -l "$dir/server.log" -w -t 60 \
    -o "-p $port -k $sock -c listen_addresses=127.0.0.1 -c max_connections=200" start >/dev/null ||
    { tail -20 "$dir/server.log" >&2; die "the cluster did not start"; }
  uri_of "$dir"
}

stop() {
  local dir="$1"
  [ -f "$dir/data/postmaster.pid" ] || return 0
  as_owner "$BIN/pg_ctl" -D "$dir/data" -m fast -w stop >/dev/null 2>&1 || true
}

# Stops the cluster and removes its socket folder (the data folder stays).
finish() {
  stop "$1"
  if [ -f "$1/sockdir" ]; then rm -rf "$(cat "$1/sockdir")" "$1/sockdir"; fi
}

cmd="${1:-}"
shift || true
case "$cmd" in
  start) [ $# -ge 1 ] || die "usage: pg.sh start DIR"; start "$1" ;;
  stop) [ $# -ge 1 ] || die "usage: pg.sh stop DIR"; stop "$1" ;;
  finish) [ $# -ge 1 ] || die "usage: pg.sh finish DIR"; finish "$1" ;;
  uri) [ $# -ge 1 ] || die "usage: pg.sh uri DIR"; uri_of "$1" ;;
  run)
    dir=""
    if [ $# -gt 0 ] && [ "$1" != "--" ]; then dir="$1"; shift; fi
    [ "${1:-}" = "--" ] && shift
    [ $# -ge 1 ] || die "usage: pg.sh run [DIR] -- COMMAND..."
    own=0
    if [ -z "$dir" ]; then dir="$(mktemp -d /tmp/revisit-pg.XXXXXX)"; own=1; fi
    chmod 755 "$dir"
    trap 'finish "$dir"; if [ "$own" -eq 1 ]; then rm -rf "$dir"; fi' EXIT
    uri="$(start "$dir")"
    echo "pg.sh: PostgreSQL 15 at $uri (data in $dir)" >&2
    REVISIT_TEST_POSTGRES="$uri" PGHOST=127.0.0.1 PGPORT="$(cat "$dir/port")" PGUSER=revisit "$@"
    ;;
  *) die "usage: pg.sh run [DIR] -- COMMAND... | start DIR | stop DIR | uri DIR" ;;
esac
