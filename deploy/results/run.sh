#!/usr/bin/env bash
# The experiments of docs/RESULTS.md at a budget two cores afford, from release binaries
# (`make results`). Every run's directory holds its config, logs, progress.jsonl, checkpoints
# and eval/ (frontier.csv/json/svg, training.svg); timings go to runs/results/timings.txt.
#
#   1. DVAC's λ grid (one training run) against SAC-PID trained at 3 budgets, same env steps,
#      updates and networks per run; the frontier plot carries the SAC-PID and SAC-λ runs as
#      markers. DVAC once more with conservative_weight 0.1.
#   2. Adaptation: the DVAC checkpoint trained on 8 hazards searched for one budget on 4 and 12
#      hazards, by the replay and the latest-state methods; reward and cost sums per cell.
#   3. λ = 0.6: DVAC's universal policy at 0.6 against SAC trained at a fixed λ = 0.6.
#
# Env: OUT (default runs/results), PID_BUDGETS (default "5 10 20"), BUDGET (default 10: the
# adaptation budget), EPISODES (default 10).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-runs/results}
PID_BUDGETS=${PID_BUDGETS:-5 10 20}
BUDGET=${BUDGET:-10}
EPISODES=${EPISODES:-10}
BIN=${BIN:-target/release}
export RUST_LOG=${RUST_LOG:-warn}
mkdir -p "$OUT"
TIMINGS="$OUT/timings.txt"
: > "$TIMINGS"

timed() { # name, command…
  local name=$1 start
  shift
  start=$(date +%s%N)
  "$@"
  local ms=$((($(date +%s%N) - start) / 1000000))
  printf '%s %d.%03d s\n' "$name" $((ms / 1000)) $((ms % 1000)) | tee -a "$TIMINGS" >&2
}

cluster() { # name, config
  rm -rf "${OUT:?}/$1"
  timed "$1" "$BIN/dvac-learner" cluster --config "$2" --actors 2 --run-dir "$OUT/$1" > "$OUT/$1.json"
}

# 1. DVAC and the baselines; DVAC again with the conservative term (eq. 32) at weight 0.1, to
#    see what it does to the cost critic's calibration (the `predicted_cost_sum` column).
cluster dvac deploy/configs/results-dvac.toml
sed "s/^conservative_weight = [0-9.]*/conservative_weight = 0.1/" deploy/configs/results-dvac.toml > "$OUT/dvac-cw0.1.toml"
cluster dvac-cw0.1 "$OUT/dvac-cw0.1.toml"
for d in $PID_BUDGETS; do
  sed "s/^cost_budget = .*/cost_budget = $d/" deploy/configs/results-sac-pid.toml > "$OUT/sac-pid-$d.toml"
  cluster "sac-pid-$d" "$OUT/sac-pid-$d.toml"
done
cluster sac-lag-0.6 deploy/configs/results-sac-lag.toml

baselines=()
for d in $PID_BUDGETS; do baselines+=(--baseline "$OUT/sac-pid-$d/eval/frontier.json"); done
baselines+=(--baseline "$OUT/sac-lag-0.6/eval/frontier.json")
timed frontier "$BIN/dvac-actor" eval --checkpoint "$OUT/dvac/checkpoints" --episodes "$EPISODES" \
  --budget "$BUDGET" --search replay --training-log "$OUT/dvac/progress.jsonl" "${baselines[@]}" \
  --out-dir "$OUT/frontier" > "$OUT/frontier.json"

# 2. Adaptation: trained on 8 hazards, searched and evaluated on 4 and 12.
for h in 4 8 12; do
  for m in replay latest; do
    timed "adapt-$h-$m" "$BIN/dvac-actor" eval --checkpoint "$OUT/dvac/checkpoints" --hazards "$h" \
      --lambdas 0 --episodes "$EPISODES" --budget "$BUDGET" --search "$m" \
      --out-dir "$OUT/adapt-$h-$m" > "$OUT/adapt-$h-$m.json"
  done
done

# 3. λ = 0.6 on the universal policy (SAC-λ's own figures are in sac-lag-0.6/eval).
timed dvac-0.6 "$BIN/dvac-actor" eval --checkpoint "$OUT/dvac/checkpoints" --lambdas 0.6 \
  --episodes "$EPISODES" --out-dir "$OUT/dvac-0.6" > "$OUT/dvac-0.6.json"

python3 deploy/results/summary.py "$OUT" | tee "$OUT/summary.md"
