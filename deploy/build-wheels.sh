#!/bin/sh
# Build exotune and every runtime dependency as wheels: the image's builder stage.
# Usage: deploy/build-wheels.sh SOURCE_DIR WHEEL_DIR  (PYTHON picks the interpreter)
set -eu
if [ "$#" -ne 2 ]; then
    echo "usage: $0 SOURCE_DIR WHEEL_DIR" >&2
    exit 64
fi
py="${PYTHON:-python3}"
mkdir -p "$2"
# Runtime dependencies only: the extras (test, bench) are never named here.
"$py" -m pip wheel --disable-pip-version-check --wheel-dir "$2" "$1"
