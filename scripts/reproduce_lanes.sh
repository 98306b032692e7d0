#!/usr/bin/env bash
# The 40-demonstration grid of the reproduction (docs/RESULTS.md) as two lanes that run
# side by side, one training each on one thread each (both cores busy):
#
#   bash scripts/reproduce_lanes.sh civil & bash scripts/reproduce_lanes.sh bc &
#
# civil: runs/reproduce-r24, CIVIL with the gate taught (mixture, target weight 1);
# bc:    runs/reproduce-r23, BC, on the same data, hard-linked from runs/reproduce-r24.
# Both weigh each demonstration's first window 10 and evaluate on 50 test episodes. Order:
# pick, stack, light, seeds 0-2 each. Every step skips what is done, and an interrupted
# training goes on from its last epoch, so rerunning a lane resumes it. At the end each
# lane archives its results and training records to docs/cells/<folder> (a few KB a cell).
set -euo pipefail
cd "$(dirname "$0")/.."
A=runs/reproduce-r24
B=runs/reproduce-r23
py=.venv/bin/python
case "${1:-}" in
civil)
  out=$A
  recipe=(--methods civil --marker-select mixture --select-target-weight 1)
  ;;
bc)
  out=$B
  recipe=(--methods bc)
  ;;
*)
  echo "usage: $0 civil|bc" >&2
  exit 2
  ;;
esac
common=(--demos 40 --first-window-weight 10 --episodes 50 --threads 1)

collect() { # task seed: reproduce's own collection (dataset()), in $A, under its lock
  mkdir -p "$A/$1"
  flock "$A/$1/seed$2-data.hdf5.lock" .venv/bin/civil-collect --task "$1" --episodes 40 \
    --play 40 --seed $(($2 * 10000)) --out "$A/$1/seed$2-data.hdf5" --append --no-progress
}

for task in pick stack light; do
  for seed in 0 1 2; do
    if [ "$out" = "$B" ]; then # the CIVIL lane's data, collected here if it is not yet
      mkdir -p "$B/$task"
      [ -e "$A/$task/seed$seed-data.hdf5" ] || collect "$task" "$seed"
      flock "$A/$task/seed$seed-data.hdf5.lock" true
      [ -e "$B/$task/seed$seed-data.hdf5" ] || ln "$A/$task/seed$seed-data.hdf5" "$B/$task/seed$seed-data.hdf5"
    fi
    "$py" bench/reproduce.py --out "$out" --tasks "$task" --seeds "$seed" "${common[@]}" "${recipe[@]}" || true
  done
done
"$py" bench/reproduce.py --out "$out" --report-only --archive "docs/cells/$(basename "$out")"
