#!/usr/bin/env bash
# A local PostgreSQL for the server tests (run as root on Debian; idempotent).
#
# Installs Debian's postgresql with apt-get when it is missing, makes sure a cluster exists,
# listens on 127.0.0.1 only and is running, creates (or resets the password of) a role and a
# database owned by it, checks a password login over TCP, and prints the SQLAlchemy URL on
# stdout -- the only thing this script prints there, so a caller can do
#
#     export EXOTUNE_TEST_POSTGRES_URL="$(bash scripts/ci_postgres.sh)"
#
# Progress goes to stderr. Override the names with EXOTUNE_PG_USER, EXOTUNE_PG_PASSWORD and
# EXOTUNE_PG_DB (letters, digits and _ only).
set -euo pipefail

PG_USER="${EXOTUNE_PG_USER:-exotune}"
PG_PASSWORD="${EXOTUNE_PG_PASSWORD:-exotune}"
PG_DB="${EXOTUNE_PG_DB:-exotune_test}"
CLUSTER=main

log() { echo "ci_postgres: $*" >&2; }
die() { log "error: $*"; exit 1; }

for value in "$PG_USER" "$PG_PASSWORD" "$PG_DB"; do
    [[ "$value" =~ ^[A-Za-z0-9_]+$ ]] || die "names and password may hold only letters, digits and _: '$value'"
done
[ "$(id -u)" -eq 0 ] || die "run me as root (I install packages and manage the cluster)"

if ! compgen -G "/usr/lib/postgresql/*/bin/postgres" >/dev/null || ! command -v pg_ctlcluster >/dev/null; then
    log "installing postgresql with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q >&2
    apt-get install -y -q postgresql >&2
fi

VERSION="$(find /usr/lib/postgresql -mindepth 1 -maxdepth 1 -printf '%f\n' | sort -V | tail -n 1)"
if [ -z "$VERSION" ] || [ ! -x "/usr/lib/postgresql/$VERSION/bin/postgres" ]; then
    die "no PostgreSQL server binaries under /usr/lib/postgresql"
fi

if ! pg_lsclusters -h | awk -v v="$VERSION" -v c="$CLUSTER" '$1 == v && $2 == c {found=1} END {exit !found}'; then
    log "creating cluster $VERSION/$CLUSTER"
    pg_createcluster "$VERSION" "$CLUSTER" >&2
fi

# Loopback only (Debian's default is 'localhost', which may also mean ::1), set in a conf.d
# file of our own so the cluster's postgresql.conf stays as the package wrote it.
restart=0
confd="/etc/postgresql/$VERSION/$CLUSTER/conf.d"
grep -Eq "^[[:space:]]*include_dir[[:space:]]*=[[:space:]]*'conf.d'" \
    "/etc/postgresql/$VERSION/$CLUSTER/postgresql.conf" \
    || die "/etc/postgresql/$VERSION/$CLUSTER/postgresql.conf does not include conf.d"
want="listen_addresses = '127.0.0.1'  # written by exotune scripts/ci_postgres.sh"
if [ "$(cat "$confd/exotune-tests.conf" 2>/dev/null || true)" != "$want" ]; then
    mkdir -p "$confd"
    echo "$want" > "$confd/exotune-tests.conf"
    restart=1
fi

status="$(pg_lsclusters -h | awk -v v="$VERSION" -v c="$CLUSTER" '$1 == v && $2 == c {print $4}')"
PORT="$(pg_lsclusters -h | awk -v v="$VERSION" -v c="$CLUSTER" '$1 == v && $2 == c {print $3}')"
if [ "$status" = online ] && [ "$restart" -eq 1 ]; then
    log "restarting $VERSION/$CLUSTER to listen on 127.0.0.1 only"
    pg_ctlcluster "$VERSION" "$CLUSTER" restart >&2
elif [ "$status" != online ]; then
    log "starting $VERSION/$CLUSTER on port $PORT"
    pg_ctlcluster "$VERSION" "$CLUSTER" start >&2
fi

for _ in $(seq 1 60); do
    pg_isready -q -h 127.0.0.1 -p "$PORT" && break
    sleep 0.5
done
pg_isready -q -h 127.0.0.1 -p "$PORT" || die "PostgreSQL did not come up on 127.0.0.1:$PORT"

as_postgres() { (cd / && runuser -u postgres -- "$@"); }
psql_admin() { as_postgres psql -p "$PORT" -X -q -v ON_ERROR_STOP=1 -tA "$@"; }

if [ "$(psql_admin -c "SELECT 1 FROM pg_roles WHERE rolname = '$PG_USER'")" = 1 ]; then
    psql_admin -c "ALTER ROLE $PG_USER WITH LOGIN PASSWORD '$PG_PASSWORD'" >&2
else
    log "creating role $PG_USER"
    psql_admin -c "CREATE ROLE $PG_USER WITH LOGIN PASSWORD '$PG_PASSWORD'" >&2
fi
if [ "$(psql_admin -c "SELECT 1 FROM pg_database WHERE datname = '$PG_DB'")" != 1 ]; then
    log "creating database $PG_DB"
    psql_admin -c "CREATE DATABASE $PG_DB OWNER $PG_USER" >&2
fi

# The tests make one schema per run in this database; check the role can log in and do that.
PGPASSWORD="$PG_PASSWORD" psql -X -q -v ON_ERROR_STOP=1 -tA -h 127.0.0.1 -p "$PORT" \
    -U "$PG_USER" -d "$PG_DB" \
    -c "CREATE SCHEMA IF NOT EXISTS ci_probe" -c "DROP SCHEMA ci_probe" >&2 \
    || die "cannot log in as $PG_USER on 127.0.0.1:$PORT/$PG_DB with its password"

log "ready: PostgreSQL $VERSION on 127.0.0.1:$PORT, database $PG_DB, role $PG_USER"
echo "postgresql+psycopg://$PG_USER:$PG_PASSWORD@127.0.0.1:$PORT/$PG_DB"
