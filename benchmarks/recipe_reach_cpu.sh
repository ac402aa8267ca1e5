#!/usr/bin/env bash
# CPU check of the recipe options on FetchReach (reach_fast defaults, 2 seeds, 8k env
# steps, evaluations of 100 episodes every 2k steps, final evaluation of 1000 episodes):
# each option on its own against the run without it. Writes config.json, final.json and
# metrics.jsonl of every run to benchmarks/results/recipe_reach_cpu/<name>/.
#   bash benchmarks/recipe_reach_cpu.sh [name ...]   (default: all)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
RESULTS=benchmarks/results/recipe_reach_cpu
SCRATCH=${SCRATCH:-/tmp/recipe_reach_cpu}
COMMON=(--seeds 2 --eval-interval 2000 --no-progress --compilation-cache None)
declare -A FLAGS=(
  [base]=""
  [no_layer_norm]="--no-layer-norm"
  [obs_norm]="--obs-norm"
  [c51]="--num-atoms 101"
  [c51_narrow]="--num-atoms 51 --v-min -10 --v-max 10"
)
NAMES=("$@")
[ ${#NAMES[@]} -eq 0 ] && NAMES=(base no_layer_norm obs_norm c51 c51_narrow)
for name in "${NAMES[@]}"; do
  out="$SCRATCH/$name"
  rm -rf "$out"
  # shellcheck disable=SC2086
  $PY -m jaxsafe.train "${COMMON[@]}" ${FLAGS[$name]} --out "$out"
  mkdir -p "$RESULTS/$name"
  cp "$out/config.json" "$out/final.json" "$out/metrics.jsonl" "$RESULTS/$name/"
done
