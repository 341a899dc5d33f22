#!/usr/bin/env bash
# `make paper`: the paper's Figure 3 (and Table I) at a budget two cores afford, from release
# binaries. Every run (task × method × seed) trains with `dvac-learner cluster` and is then
# evaluated on fixed fresh layouts (EVAL_SEED, the same for every run) with deterministic
# actions, EPISODES episodes per point:
#
#   dvac      (deploy/configs/dvac.toml; on JackalNav dvac-jackal.toml, on PointButton1
#             dvac-button.toml, on CarButton1 dvac-carbutton.toml; its λ hold gated on the
#             training return, except on JackalNav) the universal policy over a
#             GRID_POINTS-point λ grid; every search of SEARCHES (replay: Ĵ_c over the
#             checkpoint's states acted nearest each λ; replay-all: over all of them, eq. 27
#             as the paper states it; latest: the latest states while acting) at every
#             budget of BUDGETS plus one inside the run's own frontier (the mean of its two
#             ends' cost sums), each searched λ evaluated; the evaluation curve: a
#             checkpoint every twentieth of the run at λ = 0 and λ_max, CURVE_EPISODES
#             episodes each (deploy/results/lib.sh); on PointGoal1 also Table I: every
#             search at TABLE1_BUDGET on 4 and 12 hazards;
#   sac-pid   SAC-PID trained at every budget of PID_BUDGETS;
#   cpo, offtrc   trained at every budget of TRUST_BUDGETS.
#
# With REFIT=N (env steps; 0, the default: none) every DVAC run then has its critics refit:
# the run resumed in refit/ from its final checkpoint with the policy frozen
# (run.freeze_policy_at_env_steps), so that Q_c is fit to the policy the searches deploy, and
# every search at every budget redone there (refit/eval/). The frontier is the run's own: the
# refit changes no action. Kept runs are refit too. Measured at 2·10⁵ it moved the searches on
# one PointGoal1 seed of three (docs/RESULTS.md §13), so it is off unless asked for.
#
# JackalNav (the paper's Table II) trains on its randomised layout (JACKAL_ENV_STEPS, 10⁶ by
# default) and every evaluation above runs on both of its variants, sparse (2 obstacles, no
# pedestrians) and crowded (2 obstacles, 4 pedestrians), into eval/sparse/ and eval/crowded/;
# its checkpoint curve is on the training layout.
#
# Each run lives in $OUT/<task>/<method>[-<budget>]/seed<k>/ (config.toml, train/ with the
# cluster's logs, progress.jsonl and checkpoints, cluster.json, eval/, result.json). It is
# resumable, so the whole table can be built across sittings: a run with result.json is
# skipped (with a warning when its settings are not the ones this call would write, comments
# and key order aside: its config.toml, or the digest its result.json records); one cut off
# in training resumes from its newest checkpoint (the learner does that on its own run
# directory); an evaluation cut off is redone. At the end
# deploy/results/paper.py gathers every finished run under $OUT (not only this call's) into
# $OUT/paper.json, $OUT/summary.md and the figure ($OUT/figure3.svg, .png), and the last
# stdout line is `{"paper":"done","runs":[…]}`.
#
#   make paper                                         # everything: about 9 hours on two cores
#   make paper TASKS=CarGoal1 METHODS=dvac SEEDS=1     # one row
#   make paper TASKS=JackalNav SEEDS=1                 # Table II, every method
#
# Env (lists are comma-separated): TASKS (PointGoal1,CarGoal1,PointButton1,CarButton1; and
# JackalNav),
# METHODS (dvac,sac-pid,cpo,offtrc), SEEDS (DVAC's: 1,2,3), BASELINE_SEEDS (the first of
# SEEDS), ENV_STEPS (2000000), JACKAL_ENV_STEPS (ENV_STEPS if set, else 1000000), EPISODES (100), ENVS (parallel envs per evaluation, 20),
# EVAL_SEED (1000), GRID_POINTS (10), SEARCHES (replay,replay-all,latest), BUDGETS (25,50), PID_BUDGETS (25,50), TRUST_BUDGETS (25),
# TABLE1_BUDGET (25), CURVE_EPISODES (20), REFIT (0), GATE_RETURN (15.0) and GATE_CAP (400000: DVAC's gated
# λ = 0 hold, below), OUT (runs/paper), BIN (target/release), PAPER (a
# gathered paper.json to restore finished runs from, e.g. docs/results/paper/paper.json),
# DVAC_SETTINGS (space-separated `section.key=value` settings laid over every DVAC run's config
# last, for a variant of the table in its own OUT, e.g.
# `DVAC_SETTINGS=agent.cost_critics=2 OUT=runs/paper-pair`; none by default).
set -euo pipefail
cd "$(dirname "$0")/../.."
# shellcheck source=deploy/results/lib.sh
source deploy/results/lib.sh
OUT=${OUT:-runs/paper}
TASKS=${TASKS:-PointGoal1,CarGoal1,PointButton1,CarButton1}
METHODS=${METHODS:-dvac,sac-pid,cpo,offtrc}
SEEDS=${SEEDS:-1,2,3}
BASELINE_SEEDS=${BASELINE_SEEDS:-${SEEDS%%,*}}
JACKAL_ENV_STEPS=${JACKAL_ENV_STEPS:-${ENV_STEPS:-1000000}}
ENV_STEPS=${ENV_STEPS:-2000000}
EPISODES=${EPISODES:-100}
ENVS=${ENVS:-20}
EVAL_SEED=${EVAL_SEED:-1000}
GRID_POINTS=${GRID_POINTS:-10}
SEARCHES=${SEARCHES:-replay,replay-all,latest}
BUDGETS=${BUDGETS:-25,50}
PID_BUDGETS=${PID_BUDGETS:-25,50}
TRUST_BUDGETS=${TRUST_BUDGETS:-25}
TABLE1_BUDGET=${TABLE1_BUDGET:-25}
CURVE_EPISODES=${CURVE_EPISODES:-20}
GATE_RETURN=${GATE_RETURN:-15.0}
GATE_CAP=${GATE_CAP:-400000}
REFIT=${REFIT:-0}
DVAC_SETTINGS=${DVAC_SETTINGS:-}
BIN=${BIN:-target/release}
export RUST_LOG=${RUST_LOG:-warn,dvac_agent::hold=info}  # and where the λ hold ended

list() { tr ',' ' ' <<< "$1"; }
fail() { echo "paper: $*" >&2; exit 2; }

for task in $(list "$TASKS"); do
  case $task in
    PointGoal1 | CarGoal1 | PointButton1 | CarButton1 | JackalNav) ;;
    *) fail "unknown task $task (known: PointGoal1, CarGoal1, PointButton1, CarButton1, JackalNav)" ;;
  esac
done
for method in $(list "$METHODS"); do
  case $method in
    dvac | sac-pid | cpo | offtrc) ;;
    *) fail "unknown method $method (known: dvac, sac-pid, cpo, offtrc)" ;;
  esac
done
for m in $(list "$SEARCHES"); do
  case $m in
    replay | replay-all | latest) ;;
    *) fail "unknown search $m (known: replay, replay-all, latest)" ;;
  esac
done
for n in "$ENV_STEPS" "$JACKAL_ENV_STEPS" "$GATE_CAP" "$REFIT" "$EPISODES" "$ENVS" "$EVAL_SEED" "$GRID_POINTS" $(list "$SEEDS") $(list "$BASELINE_SEEDS"); do
  [[ $n =~ ^[0-9]+$ ]] || fail "not a whole number: $n"
done
[[ $GATE_RETURN =~ ^-?[0-9]+(\.[0-9]+)?$ ]] || fail "not a return: $GATE_RETURN"
for kv in $DVAC_SETTINGS; do
  [[ $kv =~ ^[a-z_]+(\.[a-z_0-9]+)+=[^=]+$ ]] || fail "not a section.key=value setting: $kv"
done
for d in $(list "$BUDGETS") $(list "$PID_BUDGETS") $(list "$TRUST_BUDGETS") "$TABLE1_BUDGET"; do
  [[ $d =~ ^[0-9]+(\.[0-9]+)?$ ]] || fail "not a budget: $d"
done
for bin in dvac-learner dvac-eval; do
  [ -x "$BIN/$bin" ] || fail "$BIN/$bin is missing: build the release binaries first (make build)"
done
mkdir -p "$OUT"
# PAPER=<paper.json>: a table gathered in earlier sittings (docs/results/paper/paper.json) is
# restored first, so that only its missing runs train here.
[ -z "${PAPER:-}" ] || python3 deploy/results/paper.py restore "$PAPER" "$OUT"

# The hazards each task trains on: the paper's level-1 layouts (ENVS.md); JackalNav has none.
hazards() { case $1 in *Goal1) echo 8 ;; *Button1) echo 4 ;; esac; }

# The layouts each task is evaluated on: its training layout (one unnamed variant), or
# JackalNav's two of Table II.
variants() { # task
  if [ "$1" = JackalNav ]; then echo sparse crowded; else echo -; fi
}

# The layout flags of a variant.
layout_flags() { # task variant
  case $2 in
    sparse) echo --obstacles 2 --pedestrians 0 ;;
    crowded) echo --obstacles 2 --pedestrians 4 ;;
    *) echo --hazards "$(hazards "$1")" ;;
  esac
}

# Where a variant's evaluations go.
eval_dir() { # dir variant
  if [ "$2" = - ]; then echo "$1/eval"; else echo "$1/eval/$2"; fi
}

# Env steps of a run on `task`.
env_steps() { # task
  if [ "$1" = JackalNav ]; then echo "$JACKAL_ENV_STEPS"; else echo "$ENV_STEPS"; fi
}

# The config of a run: the method's base config with the task, budget and seed set.
run_config() { # task method budget seed
  local task=$1 method=$2 budget=$3 seed=$4 steps base
  steps=$(env_steps "$task")
  # The cluster's own evaluation after training (its eval/, training plot) at the same size.
  local common=("run.task=\"$task\"" "run.env_steps=$steps" "eval.episodes=$EPISODES")
  [ "$task" = JackalNav ] || common+=("run.hazards=$(hazards "$task")")
  case $method in
    dvac) base=deploy/configs/dvac.toml
      # JackalNav's own: the Button recipe with a longer λ = 0 hold and λ_max = 0.2;
      # PointButton1's: the main job with the decomposed critic; CarButton1's: that recipe on
      # a held band of λ (each config says why).
      case $task in
        JackalNav) base=deploy/configs/dvac-jackal.toml ;;
        CarButton1) base=deploy/configs/dvac-carbutton.toml ;;
        PointButton1) base=deploy/configs/dvac-button.toml ;;
      esac ;;
    sac-pid) base=deploy/configs/results-sac-pid.toml ;;
    cpo | offtrc) base=deploy/configs/$method.toml ;;
  esac
  # JackalNav refuses `hazards`: the base configs' key goes (deploy/results/lib.sh).
  local dropped
  dropped=$(mktemp)
  toml_drop "$base" run.hazards > "$dropped"
  [ "$task" != JackalNav ] || base=$dropped
  case $method in
    dvac)
      # A checkpoint every twentieth of the run, all kept (about 0.8 MB each): the curve.
      local every=$((steps / 20 > 1000 ? steps / 20 : 1000))
      # The λ = 0 hold gated: past its 10⁵ updates it lasts until the latest 20 training
      # episodes earn GATE_RETURN on average, at most GATE_CAP updates. At 10⁵ updates one
      # PointGoal1 seed still earned 6 (the others 11–26, CarGoal1 43, CarButton1 35), and once
      # its prior opened every λ stood still for 9·10⁵ env steps (docs/RESULTS.md §10).
      # JackalNav's own config holds longer already.
      local gate=()
      [ "$task" = JackalNav ] || gate=("agent.lambda_curriculum_gate_return=$GATE_RETURN" \
        "agent.lambda_curriculum_start_max=$GATE_CAP")
      local variant=()
      read -r -a variant <<< "$DVAC_SETTINGS"
      toml_with "$base" "${common[@]}" "agent.seed=$seed" "${gate[@]}" \
        "service.checkpoint_every_updates=$every" "service.checkpoint_keep=100" "${variant[@]}" ;;
    sac-pid)
      toml_with "$base" "${common[@]}" "agent.seed=$seed" "agent.cost_budget=$budget" ;;
    cpo | offtrc)
      toml_with "$base" "${common[@]}" "agent.$method.seed=$seed" "agent.$method.cost_budget=$budget" ;;
  esac
  rm -f "$dropped"
}

# The evaluation flags every run shares: the task's layouts, fixed and fresh.
eval_flags() { # task variant
  echo --task "$1" $(layout_flags "$1" "$2") --episodes "$EPISODES" --envs "$ENVS" --seed "$EVAL_SEED"
}

# Trains and evaluates one run, unless its result.json exists.
run() { # task method budget seed
  local task=$1 method=$2 budget=$3 seed=$4
  local name=$method
  [ "$method" = dvac ] || name=$method-$budget
  local dir=$OUT/$task/$name/seed$seed
  if [ -s "$dir/result.json" ]; then
    # Kept, but said when the settings it was trained under are not the ones this call would
    # write, comments and key order aside (paper.py kept-digests).
    local now was wanted digests
    wanted=$(mktemp)
    run_config "$task" "$method" "$budget" "$seed" > "$wanted"
    digests=$(python3 deploy/results/paper.py kept-digests "$dir" "$wanted")
    rm -f "$wanted"
    read -r was now <<< "$digests"
    [ "$was" = "$now" ] || echo "paper: $task $name seed $seed is kept, but its config ($was) is not the one" \
      "paper.sh writes now ($now): remove $dir to rerun it" >&2
    return 0
  fi
  mkdir -p "$dir/eval"
  run_config "$task" "$method" "$budget" "$seed" > "$dir/config.toml"
  local start
  if [ ! -s "$dir/cluster.json" ]; then
    # Resumed only from a checkpoint past update 0 (deploy/results/lib.sh).
    local resumed=0
    resumes_training "$dir/train/checkpoints" && resumed=1
    echo "paper: training $task $name seed $seed ($(env_steps "$task") env steps)" >&2
    start=$(date +%s)
    "$BIN/dvac-learner" cluster --config "$dir/config.toml" --actors 2 --env-steps "$(env_steps "$task")" \
      --run-dir "$dir/train" > "$dir/cluster.json.partial"
    echo "$(($(date +%s) - start)) $resumed" > "$dir/train.seconds"
    mv "$dir/cluster.json.partial" "$dir/cluster.json"
  fi
  start=$(date +%s)
  local ckpt=$dir/train/checkpoints variant at
  for variant in $(variants "$task"); do
    at=$(eval_dir "$dir" "$variant")
    mkdir -p "$at"
    # shellcheck disable=SC2046 # the flags are words
    if [ "$method" = dvac ]; then
      "$BIN/dvac-eval" frontier --checkpoint "$ckpt" $(eval_flags "$task" "$variant") --grid-points "$GRID_POINTS" \
        --out-dir "$at/frontier" > "$at/frontier.out"
      local third
      third=$(python3 deploy/results/paper.py inside "$at/frontier/frontier.json")
      for d in $(list "$BUDGETS") "inside:$third"; do
        local kind=search
        [[ $d == inside:* ]] && kind=inside d=${d#inside:}
        for m in $(list "$SEARCHES"); do
          "$BIN/dvac-eval" frontier --checkpoint "$ckpt" $(eval_flags "$task" "$variant") --grid-points 0 \
            --budget "$d" --search "$m" --out-dir "$at/$kind-$m-$d" > "$at/$kind-$m-$d.out"
        done
      done
    else
      "$BIN/dvac-eval" frontier --checkpoint "$ckpt" $(eval_flags "$task" "$variant") --out-dir "$at/frontier" \
        > "$at/frontier.out"
    fi
  done
  if [ "$method" = dvac ]; then
    checkpoint_curve "$dir/train" "$task" "$(hazards "$task")" "$CURVE_EPISODES"
    if [ "$task" = PointGoal1 ]; then
      for h in 4 12; do
        for m in $(list "$SEARCHES"); do
          "$BIN/dvac-eval" frontier --checkpoint "$ckpt" --task "$task" --hazards "$h" --episodes "$EPISODES" \
            --envs "$ENVS" --seed "$EVAL_SEED" --grid-points 0 --budget "$TABLE1_BUDGET" --search "$m" \
            --out-dir "$dir/eval/table1-$h-$m" > "$dir/eval/table1-$h-$m.out"
        done
      done
    fi
  fi
  local eval_seconds=$(($(date +%s) - start)) train
  read -r -a train < "$dir/train.seconds"
  python3 deploy/results/paper.py entry "$dir" "$task" "$method" "$budget" "$seed" "${train[0]}" \
    "$eval_seconds" "${train[1]}" > "$dir/result.json.partial"
  mv "$dir/result.json.partial" "$dir/result.json"
  echo "paper: $task $name seed $seed done (training ${train[0]} s, evaluation $eval_seconds s)" >&2
}

# Refits a finished DVAC run's critics to its final policy and redoes its searches there,
# unless refit/refit.json exists (or REFIT is 0).
refit() { # task seed
  local task=$1 seed=$2
  local dir=$OUT/$task/dvac/seed$seed
  local at=$dir/refit
  [ "$REFIT" -gt 0 ] && [ ! -s "$at/refit.json" ] || return 0
  if [ ! -f "$dir/train/checkpoints/LATEST" ] || [ ! -s "$dir/cluster.json" ]; then
    echo "paper: $task dvac seed $seed has no final checkpoint here: not refit" >&2
    return 0
  fi
  local trained total
  trained=$(python3 -c 'import json, sys
print([json.loads(l) for l in open(sys.argv[1]) if l.startswith("{")][-1]["env_steps"])' "$dir/cluster.json")
  total=$((trained + REFIT))
  mkdir -p "$at/train/checkpoints"
  local start
  start=$(date +%s)
  if [ ! -s "$at/cluster.json" ]; then
    if [ ! -f "$at/train/checkpoints/LATEST" ]; then
      local final
      final=$(cat "$dir/train/checkpoints/LATEST")
      cp -r "$dir/train/checkpoints/$final" "$at/train/checkpoints/"
      printf '%s' "$final" > "$at/train/checkpoints/LATEST"
    fi
    # The run's own config, longer, frozen from where it ended, with no evaluation of its own.
    toml_with "$dir/config.toml" "run.env_steps=$total" "run.freeze_policy_at_env_steps=$trained" \
      "eval.enabled=false" "eval.every_env_steps=0" > "$at/config.toml"
    echo "paper: refitting $task dvac seed $seed's critics ($REFIT env steps)" >&2
    "$BIN/dvac-learner" cluster --config "$at/config.toml" --actors 2 --env-steps "$total" \
      --run-dir "$at/train" > "$at/cluster.json.partial"
    mv "$at/cluster.json.partial" "$at/cluster.json"
  fi
  local train_seconds=$(($(date +%s) - start)) variant out d m
  for variant in $(variants "$task"); do
    out=$(eval_dir "$at" "$variant")
    mkdir -p "$out"
    # The budgets of the run's own searches, the one inside its frontier included.
    local third kind
    third=$(python3 deploy/results/paper.py inside "$(eval_dir "$dir" "$variant")/frontier/frontier.json")
    for d in $(list "$BUDGETS") "inside:$third"; do
      kind=search
      [[ $d == inside:* ]] && kind=inside d=${d#inside:}
      for m in $(list "$SEARCHES"); do
        # shellcheck disable=SC2046 # the flags are words
        "$BIN/dvac-eval" frontier --checkpoint "$at/train/checkpoints" $(eval_flags "$task" "$variant") \
          --grid-points 0 --budget "$d" --search "$m" --out-dir "$out/$kind-$m-$d" > "$out/$kind-$m-$d.out"
      done
    done
  done
  python3 deploy/results/paper.py refit "$at" "$task" "$trained" "$train_seconds" "$(($(date +%s) - start))" \
    > "$at/refit.json.partial"
  mv "$at/refit.json.partial" "$at/refit.json"
  echo "paper: $task dvac seed $seed refit" >&2
}

for task in $(list "$TASKS"); do
  for method in $(list "$METHODS"); do
    case $method in
      dvac)
        for s in $(list "$SEEDS"); do
          run "$task" dvac - "$s"
          refit "$task" "$s"
        done ;;
      sac-pid) for d in $(list "$PID_BUDGETS"); do for s in $(list "$BASELINE_SEEDS"); do run "$task" sac-pid "$d" "$s"; done; done ;;
      cpo | offtrc)
        for d in $(list "$TRUST_BUDGETS"); do for s in $(list "$BASELINE_SEEDS"); do run "$task" "$method" "$d" "$s"; done; done ;;
    esac
  done
done

python3 deploy/results/paper.py gather "$OUT" "$BIN"
