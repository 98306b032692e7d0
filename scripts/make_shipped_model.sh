#!/usr/bin/env bash
# Regenerate the model that ships in the package (runtime/models/pick) from scratch, with
# this project's own pipeline: collect pick demonstrations and play data in the simulator,
# train CIVIL with the fast preset, export to ONNX, check the export, measure it.
#
#   bash scripts/make_shipped_model.sh [WORKDIR]
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-runs/shipped}"
mkdir -p "$work"
civil-collect --task pick --episodes 40 --play 40 --seed 20000 --split train --out "$work/pick.hdf5" --append
civil-data check "$work/pick.hdf5"
# The data and command of the seed-2 CIVIL cell of `bench/reproduce.py --tasks pick --demos 40`:
# collection seed 20000 (40 demonstrations + 40 play), training seed 2, the fast preset as
# it is named (nothing else about the recipe on the command line).
civil-train "$work/pick.hdf5" --method civil --preset fast --demos 40 --seed 2 --threads 2 --out "$work/civil.pt"
rm -rf "$work/export"
civil-export "$work/civil.pt" --out "$work/export"
civil-export --check "$work/export"
civil-eval --model "$work/export" --split test --episodes 50 --seed 500000 --json --plot "$work/eval-test.png"
rm -rf runtime/models/pick
cp -r "$work/export" runtime/models/pick
civil-export --check runtime/models/pick
