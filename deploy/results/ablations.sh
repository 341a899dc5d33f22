#!/usr/bin/env bash
# Issue 16's ablations: the main job (deploy/configs/dvac.toml) trained to ENV_STEPS env steps
# with one change each, to find why it un-learns past 3·10⁵ env steps. Each run goes to
# $OUT/<name>/ (its config, logs, progress.jsonl, checkpoints, eval/) and its cluster's JSON
# line to $OUT/<name>.json. About 15 minutes a run on two cores, so this is resumable: a run
# whose JSON line exists is skipped, and one that was cut off resumes from its checkpoints.
# At the end, deploy/results/ablations.py writes the table to $OUT/ablations.json.
#
#   deploy/results/ablations.sh                  # every ablation below
#   deploy/results/ablations.sh replay-1e6 ...   # just these
#
# Env: OUT (default runs/ablations), ENV_STEPS (default 2000000), SEED (default 7, the seed of
# issue 16's report), BIN (default target/release).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-runs/ablations}
ENV_STEPS=${ENV_STEPS:-2000000}
SEED=${SEED:-7}
BIN=${BIN:-target/release}
export RUST_LOG=${RUST_LOG:-warn}
mkdir -p "$OUT"

# name: `key=value` settings of the [agent] table (none: the main job as it is).
# (No reward-scale ablation: DVAC's reward R̂_λ = (1 − w)·scale·r − w·c weighs the cost
# against the scaled reward, so a scale would move every λ's trade-off, not only α's.)
declare -A ABLATIONS=(
  [baseline]=""
  [replay-1e6]="replay_capacity=1000000"
  [target-entropy-0]="target_entropy=0.0"
  [updates-0.5]="updates_per_env_step=0.5"
)
ORDER=(replay-1e6 target-entropy-0 updates-0.5 baseline)

# The main job's config with the seed and `key=value` settings of [agent]: a key the file sets
# in [agent] is replaced there, any other is added right under [agent].
config() { # settings…
  local settings=("seed=$SEED" "$@")
  awk -v settings="${settings[*]}" '
    BEGIN { n = split(settings, kv, " "); for (i = 1; i <= n; i++) { split(kv[i], p, "="); want[p[1]] = p[2] } }
    /^\[/ { section = $0 }
    section == "[agent]" && ($1 in want) && $2 == "=" { print $1 " = " want[$1]; set[$1] = 1; next }
    { print }
  ' deploy/configs/dvac.toml > "$OUT/.config.tmp"
  local add=()
  for kv in "${settings[@]}"; do
    grep -q "^${kv%%=*} = " "$OUT/.config.tmp" || add+=("${kv%%=*} = ${kv#*=}")
  done
  if [ ${#add[@]} -gt 0 ]; then
    awk -v add="$(printf '%s\n' "${add[@]}")" '{ print } $0 == "[agent]" { print add }' "$OUT/.config.tmp"
  else
    cat "$OUT/.config.tmp"
  fi
  rm -f "$OUT/.config.tmp"
}

names=("$@")
[ ${#names[@]} -gt 0 ] || names=("${ORDER[@]}")
for name in "${names[@]}"; do
  [ -v "ABLATIONS[$name]" ] || { echo "unknown ablation: $name (known: ${ORDER[*]})" >&2; exit 2; }
  if [ -s "$OUT/$name.json" ]; then
    echo "$name: done ($OUT/$name.json)" >&2
    continue
  fi
  # shellcheck disable=SC2086 # the settings are words
  config ${ABLATIONS[$name]} > "$OUT/$name.toml"
  start=$(date +%s)
  "$BIN/dvac-learner" cluster --config "$OUT/$name.toml" --actors 2 --env-steps "$ENV_STEPS" \
    --run-dir "$OUT/$name" > "$OUT/$name.json.partial"
  mv "$OUT/$name.json.partial" "$OUT/$name.json"
  echo "$name $(($(date +%s) - start)) s" | tee -a "$OUT/timings.txt" >&2
done
python3 deploy/results/ablations.py "$OUT" > "$OUT/ablations.json"
echo "table: $OUT/ablations.json" >&2
