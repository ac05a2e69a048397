#!/usr/bin/env bash
# Paper settings (10 iterations of 200 steps, beta_i = 0.5^i, delta = 0.8, H = 1000, budgets |S|,
# 10 trials, seed 0) for every domain, method and teacher group, at confidence scale 1 and 0.1;
# the mixing loop under both REGAL.C tie rules (advice, the default, and least-tried, the
# earlier rule) and with its REGAL.C replanned on UCRL2's episode rule (a variant).
# Prints one markdown row per run: final cumulative regret (mean ± se over trials) and the
# last iteration's average reward. Usage: docs/paper-settings.sh [path/to/experiment]
set -euo pipefail
exp=${1:-target/release/experiment}
row() { # domain scale method teachers [replan] [ties]
  local out last replan=${5:-iteration} ties=${6:-advice} label=$3
  [ "$replan" = episodes ] && label="$label (--replan episodes)"
  [ "$ties" = least-tried ] && [ "$3" = ours ] && label="$label (least-tried ties)"
  out=$("$exp" run --domain "$1" --confidence-scale "$2" --method "$3" --teachers "$4" --replan "$replan" \
    --ties "$ties" --trials 10 --seed 0 --jobs 2)
  last=$(echo "$out" | grep -v "^#" | tail -1)
  # columns: iter steps avg ± se regret ± se advised lambda*
  echo "| $1 | $2 | $label | $( [ "$3" = regal ] || [ "$3" = optimal ] && echo - || echo "$4") | $(echo "$last" | awk '{print $6" ± "$8}') | $(echo "$last" | awk '{print $3" ± "$5}') | $(echo "$last" | awk '{print $10}') |"
}
echo "| domain | scale | method | teachers | cumulative regret at 2000 steps | avg reward, iteration 10 | lambda* |"
echo "|---|---|---|---|---|---|---|"
for d in combination-lock grid-world block-dude; do
  for s in 1 0.1; do
    row "$d" "$s" optimal optimal:10
    row "$d" "$s" regal optimal:10
    for t in optimal:10 worst:10 random:10; do
      row "$d" "$s" ours "$t"
      row "$d" "$s" ours "$t" iteration least-tried
      row "$d" "$s" ours "$t" episodes
      row "$d" "$s" rlpa "$t"
    done
  done
done
