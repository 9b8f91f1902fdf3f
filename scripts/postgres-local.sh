#!/usr/bin/env bash
# A throwaway PostgreSQL cluster on this machine, for the study server's storage tests (and CI).
#
#   sudo scripts/postgres-local.sh start     # install (if missing), initdb, start, create the database
#   export TCA_TEST_POSTGRES_URL=postgresql+psycopg://tca@127.0.0.1:5439/tca   # printed by start and status
#   pytest -o addopts=-ra -p no:xdist tests/serve -q     # the PostgreSQL tests run instead of skipping
#   sudo scripts/postgres-local.sh status
#   sudo scripts/postgres-local.sh stop      # stops only the cluster that start started
#   sudo scripts/postgres-local.sh url       # the URL alone (eval "export TCA_TEST_POSTGRES_URL=$(...)")
#
# Needs root and a Debian-like system: Debian's postgresql package (its initdb and pg_ctl under
# /usr/lib/postgresql/<version>/bin). The cluster runs as the `postgres` user with a data
# directory of its own, $TCA_PG_DIR (default /var/lib/torchcoadapt-postgres), listens on
# 127.0.0.1 only, port $TCA_PG_PORT (default 5439), and trusts local connections: a test
# database, never a real one. The cluster of the system's own service is not touched.
set -euo pipefail

dir=${TCA_PG_DIR:-/var/lib/torchcoadapt-postgres}
port=${TCA_PG_PORT:-5439}
wait_s=${TCA_PG_WAIT_S:-30}
data=$dir/data
url="postgresql+psycopg://tca@127.0.0.1:$port/tca"

die() {
    echo "postgres-local: $*" >&2
    exit 1
}

bindir() {
    local d
    d=$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -1)
    [[ -n $d && -x $d/pg_ctl ]] && echo "$d"
}

install() {
    [[ -n $(bindir) ]] && return 0
    command -v apt-get >/dev/null || die "no PostgreSQL server binaries and no apt-get to install them"
    echo "postgres-local: installing postgresql"
    export DEBIAN_FRONTEND=noninteractive
    mkdir -p "$dir"
    apt-get install -y -q --no-install-recommends postgresql >"$dir/apt.log" 2>&1 ||
        { apt-get update -q >>"$dir/apt.log" 2>&1 &&
            apt-get install -y -q --no-install-recommends postgresql >>"$dir/apt.log" 2>&1; } ||
        die "apt-get install postgresql failed (see $dir/apt.log)"
}

as_postgres() {
    if [[ $(id -un) == postgres ]]; then "$@"; else runuser -u postgres -- "$@"; fi
}

running() {
    local b
    b=$(bindir) || return 1
    [[ -f $data/PG_VERSION ]] && as_postgres "$b/pg_ctl" -D "$data" status >/dev/null 2>&1
}

start() {
    [[ $(id -u) == 0 ]] || die "start needs root (it runs the cluster as the postgres user)"
    install
    local b
    b=$(bindir) || die "no pg_ctl found under /usr/lib/postgresql/*/bin"
    id postgres >/dev/null 2>&1 || die "no postgres user (Debian's postgresql package makes it)"
    mkdir -p "$dir"
    chown postgres: "$dir"
    if [[ ! -f $data/PG_VERSION ]]; then
        as_postgres "$b/initdb" -D "$data" -A trust -U postgres --no-sync >"$dir/initdb.log" 2>&1 ||
            die "initdb failed (see $dir/initdb.log)"
    fi
    if ! running; then
        as_postgres "$b/pg_ctl" -D "$data" -l "$dir/server.log" -w -t "$wait_s" \
            -o "-c listen_addresses=127.0.0.1 -p $port -k $dir -c fsync=on" start >/dev/null ||
            die "the server did not start (see $dir/server.log)"
    fi
    local psql=("$b/psql" -h 127.0.0.1 -p "$port" -U postgres -d postgres -tAq)
    if [[ -z $(as_postgres "${psql[@]}" -c "SELECT 1 FROM pg_roles WHERE rolname='tca'") ]]; then
        as_postgres "${psql[@]}" -c "CREATE ROLE tca LOGIN" >/dev/null
    fi
    if [[ -z $(as_postgres "${psql[@]}" -c "SELECT 1 FROM pg_database WHERE datname='tca'") ]]; then
        as_postgres "${psql[@]}" -c "CREATE DATABASE tca OWNER tca" >/dev/null
    fi
    echo "postgres-local: running on 127.0.0.1:$port (data $data)"
    echo "export TCA_TEST_POSTGRES_URL=$url"
}

stop() {
    local b
    b=$(bindir) || { echo "postgres-local: not installed"; return 0; }
    if running; then
        as_postgres "$b/pg_ctl" -D "$data" -m fast -w stop >/dev/null
        echo "postgres-local: stopped"
    else
        echo "postgres-local: not running"
    fi
}

status() {
    if running; then
        echo "postgres-local: running on 127.0.0.1:$port (data $data)"
        echo "export TCA_TEST_POSTGRES_URL=$url"
    else
        echo "postgres-local: not running"
        return 3
    fi
}

case ${1:-} in
start) start ;;
stop) stop ;;
status) status ;;
url) echo "$url" ;;
*) die "usage: $0 start|stop|status|url" ;;
esac
