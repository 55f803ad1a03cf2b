#!/usr/bin/env bash
# Set up and run the whole test suite: PostgreSQL and Chromium (as root: installed and
# started from Debian's packages), the venv with test tools, lint, then pytest. Fails when no
# test ran.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
if [ -z "${EXOTUNE_TEST_POSTGRES_URL:-}" ]; then
    if [ "$(id -u)" -eq 0 ]; then
        EXOTUNE_TEST_POSTGRES_URL="$(bash scripts/ci_postgres.sh)"
        export EXOTUNE_TEST_POSTGRES_URL
    else
        echo "not root and EXOTUNE_TEST_POSTGRES_URL unset: PostgreSQL tests will be skipped" >&2
    fi
fi
if [ "$(id -u)" -eq 0 ]; then
    bash scripts/ci_chromium.sh
else
    echo "not root: the browser tests run only if /usr/bin/chromium is installed" >&2
fi
.venv/bin/ruff check .
run_pytest() {
    set +e
    .venv/bin/python -m pytest "$@"
    local code=$?
    set -e
    if [ "$code" -eq 5 ]; then
        echo "pytest collected no tests: that is a failure" >&2
        return 1
    fi
    return "$code"
}
# The browser tests run in a process of their own: after the server suite's hundreds of
# apps, sessions and real-time loops in one process, their Playwright waits timed out, while
# alone they pass.
if [ "$#" -eq 0 ] || [ "$*" = "-q" ]; then
    run_pytest "$@" --ignore=tests/ui
    run_pytest "$@" tests/ui
else
    run_pytest "$@"
fi
