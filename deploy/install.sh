#!/bin/sh
# Install exotune from prebuilt wheels into a new virtual environment, offline: the image's
# runtime stage. Usage: deploy/install.sh WHEEL_DIR VENV_DIR  (PYTHON picks the interpreter)
set -eu
if [ "$#" -ne 2 ]; then
    echo "usage: $0 WHEEL_DIR VENV_DIR" >&2
    exit 64
fi
py="${PYTHON:-python3}"
"$py" -m venv "$2"
# --no-index: everything comes from the builder's wheels, so the runtime stage needs neither
# a network nor a compiler, and installs exactly what was built.
"$2/bin/python" -m pip install --disable-pip-version-check --no-index --find-links "$1" exotune
