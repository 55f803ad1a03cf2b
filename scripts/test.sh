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
# A suite run in the background (``run_pytest ... >log 2>&1 &``): its output is shown when
# it is waited for, and its failure fails the run.
wait_bg() {
    local pid="$1" log="$2" what="$3" code=0
    wait "$pid" || code=$?
    echo "--- $what ---"
    cat "$log"
    return "$code"
}
if [ "$#" -eq 0 ] || [ "$*" = "-q" ]; then
    logs="$(mktemp -d)"
    # Processes overlapped where they do not disturb each other's timing, so the whole suite
    # stays well under 15 minutes on 2 cores:
    # - the deployment tests (a clean venv's install: mostly waiting on pip) and the security
    #   and core tests (a minute of CPU) run beside the start of the server suite, whose
    #   real-time and load tests (tests/reliability) come last, after they have finished;
    # - the browser tests run in a process of their own (after the server suite's hundreds of
    #   apps, sessions and real-time loops in one process, their Playwright waits timed out,
    #   while alone they pass), beside the schemathesis run, which waits on nothing.
    run_pytest "$@" tests/deploy >"$logs/deploy.log" 2>&1 &
    deploy=$!
    run_pytest "$@" tests/security tests/test_*.py >"$logs/core.log" 2>&1 &
    core=$!
    main_code=0
    run_pytest "$@" tests/server || main_code=$?
    wait_bg "$core" "$logs/core.log" "tests/security and the core tests" || main_code=$?
    wait_bg "$deploy" "$logs/deploy.log" "tests/deploy" || main_code=$?
    run_pytest "$@" tests/reliability || main_code=$?
    run_pytest "$@" tests/server_schemathesis >"$logs/schemathesis.log" 2>&1 &
    fuzz=$!
    run_pytest "$@" tests/ui || main_code=$?
    wait_bg "$fuzz" "$logs/schemathesis.log" "tests/server_schemathesis" || main_code=$?
    rm -rf "$logs"
    exit "$main_code"
else
    run_pytest "$@"
fi
