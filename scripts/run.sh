#!/usr/bin/env bash
# Set up and run the main job on embedded defaults: the API on SQLite, on 127.0.0.1:8000.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/exotune serve "$@"
