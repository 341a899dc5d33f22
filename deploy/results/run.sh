#!/usr/bin/env bash
# The experiments of docs/RESULTS.md at a budget two cores afford, from release binaries
# (`make results`). Every run's directory holds its config, logs, progress.jsonl, checkpoints
# and eval/ (frontier.csv/json/svg/png, training.svg/png); timings go to runs/results/timings.txt.
#
#   1. DVAC's λ grid (one training run) against SAC-PID trained at 3 budgets, same env steps,
#      updates and networks per run; the frontier plot carries the SAC-PID and SAC-λ runs as
#      markers. DVAC once more with conservative_weight 0.1. The trust-region baselines CPO and
#      OffTRC (deploy/configs/cpo.toml, offtrc.toml) at the same 3 budgets and env steps, also
#      markers on the plot.
#   2. Adaptation: the DVAC checkpoint trained on 8 hazards searched for one budget on 4 and 12
#      hazards, by the replay and the latest-state methods; reward and cost sums per cell.
#   3. λ = 0.6: DVAC's universal policy at 0.6 against SAC trained at a fixed λ = 0.6 (the
#      paper's comparison; 0.6 is past this budget's prior, λ ≤ 0.3), and the same at λ = 0.15.
#   4. Budget sweep: the replay and latest searches at budgets across the frontier, each
#      searched λ evaluated — how well Ĵ_c is calibrated.
#   5. The main job again on seeds 2 and 3 (SEEDS): its ρ and its search at d = BUDGET.
#
# Env: OUT (default runs/results), PID_BUDGETS (default "30 45 60": SAC-PID's, CPO's and OffTRC's),
# TRUST (default "cpo offtrc"; empty: no trust-region runs), BUDGET (default 60: the
# search and adaptation budget), EPISODES (default 100: one episode's cost sum has a spread of
# 25–45, so 20 per λ leave the grid's ranks to chance), ENVS (parallel envs per evaluation, 20).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-runs/results}
PID_BUDGETS=${PID_BUDGETS:-30 45 60}
BUDGET=${BUDGET:-60}
EPISODES=${EPISODES:-100}
ENVS=${ENVS:-20}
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
cluster dvac deploy/configs/dvac.toml
sed "s/^conservative_weight = [0-9.]*/conservative_weight = 0.1/" deploy/configs/dvac.toml > "$OUT/dvac-cw0.1.toml"
cluster dvac-cw0.1 "$OUT/dvac-cw0.1.toml"
for d in $PID_BUDGETS; do
  sed "s/^cost_budget = .*/cost_budget = $d/" deploy/configs/results-sac-pid.toml > "$OUT/sac-pid-$d.toml"
  cluster "sac-pid-$d" "$OUT/sac-pid-$d.toml"
done
cluster sac-lag-0.6 deploy/configs/results-sac-lag.toml
sed "s/^lambda = 0.6/lambda = 0.15/" deploy/configs/results-sac-lag.toml > "$OUT/sac-lag-0.15.toml"
cluster sac-lag-0.15 "$OUT/sac-lag-0.15.toml"
for algorithm in ${TRUST:-cpo offtrc}; do
  for d in $PID_BUDGETS; do
    sed "s/^cost_budget = [0-9.]*/cost_budget = $d.0/" "deploy/configs/$algorithm.toml" > "$OUT/$algorithm-$d.toml"
    cluster "$algorithm-$d" "$OUT/$algorithm-$d.toml"
  done
done

baselines=()
for d in $PID_BUDGETS; do baselines+=(--baseline "$OUT/sac-pid-$d/eval/frontier.json"); done
baselines+=(--baseline "$OUT/sac-lag-0.6/eval/frontier.json" --baseline "$OUT/sac-lag-0.15/eval/frontier.json")
for algorithm in ${TRUST:-cpo offtrc}; do
  for d in $PID_BUDGETS; do baselines+=(--baseline "$OUT/$algorithm-$d/eval/frontier.json"); done
done
timed frontier "$BIN/dvac-eval" frontier --checkpoint "$OUT/dvac/checkpoints" --episodes "$EPISODES" --envs "$ENVS" \
  --budget "$BUDGET" --search replay --training-log "$OUT/dvac/progress.jsonl" "${baselines[@]}" \
  --out-dir "$OUT/frontier" > "$OUT/frontier.json"

# 2. Adaptation: trained on 8 hazards, searched and evaluated on 4 and 12. The replay cells
#    evaluate the whole grid on their layout too (its frontier plot, the searched λ ringed).
for h in 4 8 12; do
  for m in replay latest; do
    if [ "$m" = replay ]; then grid=(--grid-points 10); else grid=(--grid-points 0); fi
    timed "adapt-$h-$m" "$BIN/dvac-eval" frontier --checkpoint "$OUT/dvac/checkpoints" --hazards "$h" \
      "${grid[@]}" --episodes "$EPISODES" --envs "$ENVS" --budget "$BUDGET" --search "$m" \
      --out-dir "$OUT/adapt-$h-$m" > "$OUT/adapt-$h-$m.json"
  done
done

# 3. λ = 0.6 and 0.15 on the universal policy (SAC-λ's own figures are in sac-lag-*/eval).
for l in 0.6 0.15; do
  timed "dvac-$l" "$BIN/dvac-eval" frontier --checkpoint "$OUT/dvac/checkpoints" --lambdas "$l" \
    --episodes "$EPISODES" --envs "$ENVS" --out-dir "$OUT/dvac-$l" > "$OUT/dvac-$l.json"
done

# 4. The budget sweep, on the training layout.
for d in ${SWEEP_BUDGETS:-20 30 40 50 60 70 80}; do
  for m in replay latest; do
    "$BIN/dvac-eval" frontier --checkpoint "$OUT/dvac/checkpoints" --grid-points 0 --episodes "$EPISODES" --envs "$ENVS" \
      --budget "$d" --search "$m" --out-dir "$OUT/sweep-$d-$m" > "$OUT/sweep-$d-$m.json"
  done
done

# 5. The main job on more seeds (SEEDS, default "2 3"): how much of the frontier is the seed's.
for s in ${SEEDS:-2 3}; do
  sed "s/^seed = 1/seed = $s/" deploy/configs/dvac.toml > "$OUT/dvac-seed$s.toml"
  cluster "dvac-seed$s" "$OUT/dvac-seed$s.toml"
  "$BIN/dvac-eval" frontier --checkpoint "$OUT/dvac-seed$s/checkpoints" --grid-points 0 --episodes "$EPISODES" \
    --envs "$ENVS" --budget "$BUDGET" --search latest --out-dir "$OUT/dvac-seed$s-latest" > "$OUT/dvac-seed$s-latest.json"
done

python3 deploy/results/summary.py "$OUT" | tee "$OUT/summary.md"
