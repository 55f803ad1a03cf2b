#!/usr/bin/env bash
# Debian's Chromium for the dashboard's browser tests (run as root on Debian; idempotent).
#
# The tests drive /usr/bin/chromium with the Python playwright package; they never download a
# browser of their own (no `playwright install`). Installs the chromium package with apt-get
# when it is missing, then checks that it starts headless. Progress goes to stderr.
set -euo pipefail

log() { echo "ci_chromium: $*" >&2; }
die() { log "error: $*"; exit 1; }

[ "$(id -u)" -eq 0 ] || die "run me as root (I install packages)"

if [ ! -x /usr/bin/chromium ]; then
    log "installing chromium with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q >&2
    apt-get install -y -q chromium >&2
fi

version="$(timeout 60 /usr/bin/chromium --headless --no-sandbox --disable-gpu --version 2>/dev/null)" \
    || die "/usr/bin/chromium does not start"
log "ready: $version"
