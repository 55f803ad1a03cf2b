#!/usr/bin/env bash
# Regenerate the figures the README shows (never drawn by hand): the paper experiment
# (seed 0, 20 virtual patients) and the presets' membership functions and surfaces.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
out="$(mktemp -d)"
.venv/bin/exotune experiment paper --out "$out/exp" --seed 0 --patients 20
.venv/bin/exotune fuzzy plot preset:f_Ed --out "$out/fuzzy"
.venv/bin/exotune fuzzy plot preset:f_Eo --out "$out/fuzzy"
mkdir -p docs/img
cp "$out/exp/fig4.png" docs/img/fig4.png
cp "$out/exp/population.png" docs/img/population.png
cp "$out"/fuzzy/*.png docs/img/
echo "figures written to docs/img/"
