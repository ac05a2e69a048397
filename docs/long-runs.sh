#!/usr/bin/env bash
# Long runs behind docs/learning.md (seed 0, 3 trials each, --jobs 2):
#  1. REGAL.C alone, learning curves on the three domains at confidence scale 1 and 0.1
#     (20 iterations of 50,000 steps = 1M steps).
#  2. Ten worst teachers: the mixing loop vs REGAL.C vs RLPA over the same long horizons
#     (lock and Block Dude 1M steps; grid world 10M steps, where REGAL.C needs that long).
# Usage: docs/long-runs.sh [path/to/experiment] > long-runs.txt   (about 3 minutes on 2 cores)
set -euo pipefail
exp=${1:-target/release/experiment}
run() { echo; echo "\$ experiment run $*"; "$exp" run --trials 3 --seed 0 --jobs 2 "$@"; }
for d in combination-lock grid-world block-dude; do
  for s in 1 0.1; do
    run --domain "$d" --method regal --confidence-scale "$s" --iterations 20 --steps 50000
  done
done
for s in 1 0.1; do
  for m in ours regal rlpa; do
    run --domain combination-lock --teachers worst:10 --method "$m" --confidence-scale "$s" --iterations 20 --steps 50000
  done
done
run --domain grid-world --teachers worst:10 --method ours --confidence-scale 0.1 --iterations 200 --steps 50000
run --domain grid-world --teachers worst:10 --method regal --confidence-scale 0.1 --iterations 200 --steps 50000
run --domain grid-world --teachers worst:10 --method rlpa --confidence-scale 0.1 --iterations 200 --steps 50000
for m in ours regal rlpa; do
  run --domain block-dude --teachers worst:10 --method "$m" --confidence-scale 0.1 --iterations 20 --steps 50000
done
