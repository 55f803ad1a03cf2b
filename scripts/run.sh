#!/usr/bin/env bash
# Set up and run the main job on embedded defaults (today: the paper's controllers demo).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/exotune demo "$@"
