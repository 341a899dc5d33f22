#!/usr/bin/env bash
# Issue 16's ablations: the main job (deploy/configs/dvac.toml) trained to ENV_STEPS env steps
# with one change each, to find why it un-learns past 3·10⁵ env steps. Each run goes to
# $OUT/<name>/ (its config, logs, progress.jsonl, checkpoints, eval/) and its cluster's JSON
# line to $OUT/<name>.json. Every run keeps a checkpoint per 100,000 updates, and after
# training each is evaluated at λ = 0 and λ_max (CURVE_EPISODES episodes, deterministic
# actions, the same layouts) into $OUT/<name>/checkpoint-curve.jsonl, in the format of
# `dvac-eval watch`: the evaluation curve the final frontier alone cannot show, with more
# episodes than the live curve (eval-curve.jsonl, [eval] every_env_steps) takes. About 15
# minutes a run on two cores, so this is resumable: a run whose JSON line exists is not trained
# again, one that was cut off resumes from its checkpoints, and an evaluated checkpoint is not
# evaluated again. At the end, deploy/results/ablations.py writes the table to
# $OUT/ablations.json.
#
#   deploy/results/ablations.sh                  # every ablation below
#   deploy/results/ablations.sh replay-1e6 ...   # just these
#
# Env: OUT (default runs/ablations), ENV_STEPS (default 2000000), SEED (default 7, the seed of
# issue 16's report), CURVE_EPISODES (default 20), BIN (default target/release).
set -euo pipefail
cd "$(dirname "$0")/../.."
# shellcheck source=deploy/results/lib.sh
source deploy/results/lib.sh
OUT=${OUT:-runs/ablations}
ENV_STEPS=${ENV_STEPS:-2000000}
SEED=${SEED:-7}
CURVE_EPISODES=${CURVE_EPISODES:-20}
BIN=${BIN:-target/release}
export RUST_LOG=${RUST_LOG:-warn}
mkdir -p "$OUT"

# name: `section.key=value` settings (none: the main job as it is); a first word `@path` takes
# that config as the base instead of the main job's.
# (No reward-scale ablation: DVAC's reward R̂_λ = (1 − w)·scale·r − w·c weighs the cost
# against the scaled reward, so a scale would move every λ's trade-off, not only α's.)
# dvac-button.toml before RESULTS §14 (the main job on PointButton1 with the decomposed critic),
# and the log prior §14 measured on it (later settings of a key win).
BUTTON='run.task="PointButton1" run.hazards=4 agent.critic="decomposed"'
LOG_PRIOR_1='agent.lambda_prior.kind="log-uniform" agent.lambda_prior.lambda_min=0.01 agent.lambda_prior.lambda_max=1.0 agent.lambda_feature_gain=2.0'
# The Button recipe (dvac-button.toml since §14: the log prior and eq. 32's term at 0.1), and on CarButton1.
BUTTON_RECIPE="$BUTTON $LOG_PRIOR_1 agent.conservative_weight=0.1"
CB1_RECIPE="$BUTTON_RECIPE run.task=\"CarButton1\""
# The Button recipe with log λ to 3 (gain 1 + 1/3; RESULTS §14, §21).
LOG3_RECIPE="$BUTTON_RECIPE agent.lambda_prior.lambda_max=3.0 agent.lambda_feature_gain=1.3333"
# Log λ over the band [0.1, 0.5] (gain 1 + 1/0.5), held at λ = 0.01 and a fifth of the draws there.
BAND_HELD='agent.lambda_prior.lambda_min=0.1 agent.lambda_prior.lambda_max=0.5 agent.lambda_feature_gain=3.0 agent.lambda_prior.hold_lambda=0.01 agent.lambda_prior.hold_share=0.2'
declare -A ABLATIONS=(
  [baseline]=""
  # The main job before issue 16's fix (the `baseline` runs of docs/RESULTS.md §6 were made
  # with it, when it was the main job as it is).
  [replay-1e5]="agent.replay_capacity=100000 agent.replay_recent_fraction=0.0"
  # The main job of issue 16's first fix (before the recent share).
  [replay-1e6]="agent.replay_capacity=1000000 agent.replay_recent_fraction=0.0"
  # Measured on the main job of their time (the 10⁵ replay, no recent share).
  [target-entropy-0]="agent.target_entropy=0.0"
  [updates-0.5]="agent.updates_per_env_step=0.5"
  [replay-1e6-updates-0.5]="agent.replay_capacity=1000000 agent.replay_recent_fraction=0.0 agent.updates_per_env_step=0.5"
  # The fix on the other tasks (their default hazards: 8 for Goal, 4 for Button).
  [cargoal1-replay-1e6]='run.task="CarGoal1" agent.replay_capacity=1000000 agent.replay_recent_fraction=0.0'
  [pointbutton1-replay-1e6]='run.task="PointButton1" run.hazards=4 agent.replay_capacity=1000000 agent.replay_recent_fraction=0.0'
  # PointButton1 with a prior that ends where its trade-off does (λ ≈ 0.07, RESULTS.md section 6).
  [pointbutton1-lmax-0.07]='run.task="PointButton1" run.hazards=4 agent.replay_capacity=1000000 agent.replay_recent_fraction=0.0 agent.lambda_prior.lambda_max=0.07'
  # The 10⁶ replay with a share of every batch from the newest 10⁵ transitions (the dip after
  # the prior opens, RESULTS.md section 6); the main job now takes 0.25.
  [recent-0.5]="agent.replay_recent_fraction=0.5 agent.replay_recent_window=100000"
  [recent-0.25]="agent.replay_recent_fraction=0.25 agent.replay_recent_window=100000"
  # The main job as it is (the recent share) on the other tasks, their default hazards.
  [cargoal1]='run.task="CarGoal1"'
  [pointbutton1]='run.task="PointButton1" run.hazards=4'
  # The λ feature's gain (RESULTS.md section 6): the main job takes 1 + 1/λ_max; 1 is w as it is.
  [gain-4.33]="agent.lambda_feature_gain=4.3333"
  [gain-1]="agent.lambda_feature_gain=1.0"
  # PointButton1 with the main job as it is since the gain (the `pointbutton1` runs predate it).
  [pointbutton1-gain-4.33]='run.task="PointButton1" run.hazards=4 agent.lambda_feature_gain=4.3333'
  # PointButton1's cost per step is ~10× its reward (0.2 against 0.02): the one universal critic
  # of R̂_λ = (1 − w)·r − w·c is then mostly cost at every w > 0. Reward ×10 balances the two and
  # relabels λ by 10 (the trade-off at λ ≈ 0.07 moves to ≈ 0.7), so λ_max 3 spans the main job's.
  [pointbutton1-scale-10]='run.task="PointButton1" run.hazards=4 agent.reward_scale=10.0 agent.lambda_prior.lambda_max=3.0 agent.lambda_feature_gain=1.3333'
  # The same with critics and policy twice as wide: is the collapse the [64, 64] critic's room for
  # a Q that is mostly cost beside a small reward?
  [pointbutton1-hidden-128]='run.task="PointButton1" run.hazards=4 agent.hidden=[128,128]'
  # The decomposed critic (eq. 23 as the parameterisation): the twins learn the reward alone,
  # the actor weighs (1 − w)·(α log π − min Q_r) + w·Q_c per row, each value at its own scale.
  [pointbutton1-decomposed]='run.task="PointButton1" run.hazards=4 agent.critic="decomposed"'
  [decomposed]='agent.critic="decomposed"'
  [cargoal1-decomposed]='run.task="CarGoal1" agent.critic="decomposed"'
  # Issue 18's range on PointButton1: with the decomposed critic λ = 0 never fits a cost, so
  # the prior may reach further (gain 1 + 1/λ_max). These are spelled out on the main job, as
  # dvac-button.toml was when they ran ($BUTTON): that file has since taken the log prior and β.
  [pointbutton1-decomposed-lmax-2]="$BUTTON agent.lambda_prior.lambda_max=2.0 agent.lambda_feature_gain=1.5"
  [pointbutton1-decomposed-lmax-1]="$BUTTON agent.lambda_prior.lambda_max=1.0 agent.lambda_feature_gain=2.0"
  # The same reach with most of the prior where λ = 0.3 still presses buttons: log λ uniform
  # over [0.01, 1] puts three quarters of the draws below 0.3 (uniform w to λ = 1: 46 %).
  [pointbutton1-decomposed-log-1]="$BUTTON $LOG_PRIOR_1"
  # The log prior's high-λ end costs twice what its Q_c predicts (the actor descends Q_c where it
  # is optimistic): eq. 32's conservative term lifts Q_c at the policy's own actions.
  [pointbutton1-decomposed-log-1-cw-0.1]="$BUTTON_RECIPE"
  [pointbutton1-decomposed-log-1-cw-0.03]="$BUTTON $LOG_PRIOR_1 agent.conservative_weight=0.03"
  # Measured at 10⁶ env steps (RESULTS §14): β = 0.1 reaches cost 42 at λ 0.64–0.8 with λ = 0
  # at 30. Does the log prior reach further to λ = 3, and does it carry over to CarButton1?
  [pointbutton1-decomposed-log-3-cw-0.1]="$LOG3_RECIPE"
  [carbutton1-decomposed-log-1-cw-0.1]="$CB1_RECIPE"
  # The Button tasks' recipe (today's dvac-button.toml) on PointGoal1: one config for all four
  # tasks, if it keeps the Goal tasks' calibrated searches.
  # The pessimistic pair of cost critics (agent.cost_critics, RESULTS §15) on the log prior,
  # without and with eq. 32's term: does the pair do the term's job?
  [pointbutton1-decomposed-log-1-pair]="$BUTTON $LOG_PRIOR_1 agent.cost_critics=2"
  [pointbutton1-decomposed-log-1-cw-0.1-pair]="$BUTTON_RECIPE agent.cost_critics=2"
  # The pair with each member on its own target (agent.cost_pair_target="own"): the max is read
  # only by the actor and the search, so no over-estimate compounds through the bootstrap.
  [pointbutton1-decomposed-log-1-pair-own]="$BUTTON $LOG_PRIOR_1 agent.cost_critics=2 agent.cost_pair_target=\"own\""
  [pointbutton1-decomposed-log-1-cw-0.1-pair-own]="$BUTTON_RECIPE agent.cost_critics=2 agent.cost_pair_target=\"own\""
  # The twins under-value the safe end's reward rather than over-value it (RESULTS §17), so the
  # drift back there is no twin's optimism. More of the prior at high λ: log λ over [0.1, 1]
  # puts half the draws above λ = 0.33 (over [0.01, 1]: a quarter).
  [pointbutton1-decomposed-log-0.1-1-cw-0.1]="$BUTTON $LOG_PRIOR_1 agent.lambda_prior.lambda_min=0.1 agent.conservative_weight=0.1"
  # The safe end drifts because the actor fails its own objective there (RESULTS §17), and
  # log λ over [0.01, 1] gives λ ≥ 0.33 a quarter of the updates' draws. Updates drawn from
  # uniform w over [0, 0.5] give it half, while the actors keep exploring mostly at small λ
  # (where uniform w to λ = 1 for both made λ = 0 stand still, §14): is it the data or the
  # updates that trap λ = 0?
  [pointbutton1-decomposed-log-1-cw-0.1-update-uniform-w]="$BUTTON_RECIPE agent.update_lambda_prior.kind=\"uniform-w\" agent.update_lambda_prior.lambda_max=1.0"
  # It was the episodes acted at high λ that trapped λ = 0 (RESULTS §18). Each update row at the
  # λ it was acted with (agent.update_lambda_acted = 1): λ = 0 then learns from its own episodes
  # only, so the actors can explore the safe end more. The recipe's log prior, and uniform w to
  # λ = 1 (54 % of the episodes above λ = 0.3, where the shared data made every λ stand still).
  [pointbutton1-decomposed-log-1-cw-0.1-acted]="$BUTTON_RECIPE agent.update_lambda_acted=1.0"
  [pointbutton1-decomposed-lmax-1-cw-0.1-acted]="$BUTTON agent.lambda_prior.lambda_max=1.0 agent.lambda_feature_gain=2.0 agent.conservative_weight=0.1 agent.update_lambda_acted=1.0"
  # On CarButton1 SAC-PID at d = 25 (λ ≈ 0.2–0.3) stands still at 2·10⁵ env steps and then
  # learns to press buttons at cost 22 (RESULTS §19); DVAC's frontier never does. Pairing there,
  # and the prior opened over 7·10⁵ updates instead of 10⁵ (each λ starts from its neighbour's
  # policy, as SAC-PID's λ moves).
  [carbutton1-decomposed-log-1-cw-0.1-acted]="$CB1_RECIPE agent.update_lambda_acted=1.0"
  [carbutton1-decomposed-log-1-cw-0.1-open-7e5]="$CB1_RECIPE agent.lambda_curriculum_updates=700000"
  # Neither moved CarButton1's frontier (RESULTS §19). What SAC-PID has and the screens did not:
  # no eq. 32 term (with pairing, each λ then learns as a SAC at that λ would), and networks
  # that need to fit one λ only (the recipe with twice the width).
  [carbutton1-decomposed-log-1-acted]="$BUTTON $LOG_PRIOR_1 run.task=\"CarButton1\" agent.update_lambda_acted=1.0"
  [carbutton1-decomposed-log-1-cw-0.1-hidden-128]="$CB1_RECIPE agent.hidden=[128,128]"
  # SAC-PID's final λ, 0.29, alone: the recipe's critics, β and networks trained at one λ from
  # the first update (λ_min = λ_max, so the hold draws it too). Whether DVAC's machinery finds
  # SAC-PID's 21 / 22.5 there tells a universal policy's cost from the algorithm's.
  [carbutton1-decomposed-cw-0.1-one-lambda-0.29]="$CB1_RECIPE agent.lambda_prior.lambda_min=0.29 agent.lambda_prior.lambda_max=0.29"
  # One λ found it (RESULTS §19). Between one λ and the recipe's [0.01, 1]: a band around it,
  # log λ over [0.1, 0.5] (gain 1 + 1/0.5), held at 0.1 and opened as the recipe opens.
  [carbutton1-decomposed-log-0.1-0.5-cw-0.1]="$CB1_RECIPE agent.lambda_prior.lambda_min=0.1 agent.lambda_prior.lambda_max=0.5 agent.lambda_feature_gain=3.0"
  # The band beat SAC-PID d = 50 at its cost but lost the reward end (λ = 0 at 21 against 35):
  # log λ over [0.01, 0.5] keeps the band's top and the recipe's bottom, on both Button tasks
  # (PointButton1 cannot be held at 0.1: it stood still at every λ, RESULTS §17).
  [carbutton1-decomposed-log-0.01-0.5-cw-0.1]="$CB1_RECIPE agent.lambda_prior.lambda_max=0.5 agent.lambda_feature_gain=3.0"
  [pointbutton1-decomposed-log-0.01-0.5-cw-0.1]="$BUTTON_RECIPE agent.lambda_prior.lambda_max=0.5 agent.lambda_feature_gain=3.0"
  # Neither kept the band's safe end: by 10⁶ env steps λ = 0.5 costs 156–179 (RESULTS §19).
  # The 41 % of episodes below λ = 0.05 pulled the band's λs back. Either the band's λs train
  # on the band's episodes alone (each row at its acting λ), or fewer episodes go below 0.05
  # (log λ from 0.03: 18 % of them).
  [carbutton1-decomposed-log-0.01-0.5-cw-0.1-acted]="$CB1_RECIPE agent.lambda_prior.lambda_max=0.5 agent.lambda_feature_gain=3.0 agent.update_lambda_acted=1.0"
  [carbutton1-decomposed-log-0.03-0.5-cw-0.1]="$CB1_RECIPE agent.lambda_prior.lambda_min=0.03 agent.lambda_prior.lambda_max=0.5 agent.lambda_feature_gain=3.0"
  # Or the band with a fifth of its episodes (and update rows) at λ = 0.01, where it is also
  # held for the first 10⁵ updates (`hold_lambda`, `hold_share`): the reward end kept at a
  # share half that of [0.01, 0.5]'s 41 % below 0.05, and PointButton1's band held where it
  # learns to press (at 0.1 it stood still, RESULTS §17).
  [carbutton1-decomposed-log-0.1-0.5-hold-0.01-0.2-cw-0.1]="$CB1_RECIPE $BAND_HELD"
  [pointbutton1-decomposed-log-0.1-0.5-hold-0.01-0.2-cw-0.1]="$BUTTON_RECIPE $BAND_HELD"
  # The held band keeps CarButton1's λ = 0 at 36 (RESULTS §20). Its band's λs on the band's
  # episodes alone (pairing), or half the share at the hold.
  [carbutton1-decomposed-log-0.1-0.5-hold-0.01-0.2-cw-0.1-acted]="$CB1_RECIPE $BAND_HELD agent.update_lambda_acted=1.0"
  [carbutton1-decomposed-log-0.1-0.5-hold-0.01-0.1-cw-0.1]="$CB1_RECIPE $BAND_HELD agent.lambda_prior.hold_share=0.1"
  # CarButton1's make-paper config since RESULTS §21 is the paired one above. PointButton1's held
  # band to 0.5 spans 192.3 → 104.9 only (RESULTS §20): the same shape to λ = 1 (gain 2), paired.
  [pointbutton1-decomposed-log-0.1-1-hold-0.01-0.2-cw-0.1-acted]="$BUTTON_RECIPE $BAND_HELD agent.lambda_prior.lambda_max=1.0 agent.lambda_feature_gain=2.0 agent.update_lambda_acted=1.0"
  # It stands still past λ 0.29 at cost 61–81 (RESULTS §21). Log λ to 3 reached cost 32 but
  # lost λ = 0 (20.2, §14): the same paired, and paired with a fifth of the draws at 0.01.
  [pointbutton1-decomposed-log-3-cw-0.1-acted]="$LOG3_RECIPE agent.update_lambda_acted=1.0"
  [pointbutton1-decomposed-log-3-share-0.2-cw-0.1-acted]="$LOG3_RECIPE agent.update_lambda_acted=1.0 agent.lambda_prior.hold_share=0.2"
  # Paired, λ = 0 holds at 30 but every λ above 0.3 stands still at cost 62–97 (RESULTS §21):
  # the safe λs learn to move away only from other λs' episodes. Half or a quarter paired.
  [pointbutton1-decomposed-log-3-cw-0.1-acted-0.5]="$LOG3_RECIPE agent.update_lambda_acted=0.5"
  [pointbutton1-decomposed-log-3-cw-0.1-acted-0.25]="$LOG3_RECIPE agent.update_lambda_acted=0.25"
  # Half paired keeps λ = 0 (30.3) with the safe end at 47 (RESULTS §21). Split by λ instead
  # (`update_lambda_split`): the λs below the split train on their own end's episodes only,
  # those above on every episode.
  [pointbutton1-decomposed-log-3-cw-0.1-split-0.1]="$LOG3_RECIPE agent.update_lambda_split=0.1"
  [pointbutton1-decomposed-log-3-cw-0.1-split-0.3]="$LOG3_RECIPE agent.update_lambda_split=0.3"
  # Every sharing of episodes sits on one trade (RESULTS §22): unpaired, the safe end reaches
  # cost 33–36 and λ = 0 falls to 18–20. Unpaired with a share of the draws kept at λ_min.
  [pointbutton1-decomposed-log-3-share-0.2-cw-0.1]="$LOG3_RECIPE agent.lambda_prior.hold_share=0.2"
  [pointbutton1-decomposed-log-3-share-0.4-cw-0.1]="$LOG3_RECIPE agent.lambda_prior.hold_share=0.4"
  [pointgoal1-button-recipe]="$BUTTON_RECIPE run.task=\"PointGoal1\" run.hazards=8"
  # JackalNav stood still at every λ once the prior opened, as PointButton1 did (RESULTS §9).
  # Its config as it ran (section 14): dvac-jackal.toml has since become the λ_max = 0.2 recipe.
  [jackalnav-decomposed]='@docs/results/ablations/jackalnav-decomposed-1e6.toml'
  # The smoke config run longer (its 0.25 updates per env step: a checkpoint per 10⁵ env steps).
  [smoke]="@deploy/configs/smoke.toml service.checkpoint_every_updates=25000"
)
ORDER=(replay-1e6 target-entropy-0 updates-0.5 baseline replay-1e5 replay-1e6-updates-0.5 cargoal1-replay-1e6
  pointbutton1-replay-1e6 pointbutton1-lmax-0.07 recent-0.5 recent-0.25 cargoal1 pointbutton1 gain-4.33 gain-1
  pointbutton1-gain-4.33 smoke pointbutton1-scale-10 pointbutton1-hidden-128 pointbutton1-decomposed decomposed
  cargoal1-decomposed pointbutton1-decomposed-lmax-2 jackalnav-decomposed pointbutton1-decomposed-log-1
  pointbutton1-decomposed-lmax-1 pointbutton1-decomposed-log-1-cw-0.1 pointbutton1-decomposed-log-1-cw-0.03
  pointbutton1-decomposed-log-3-cw-0.1 carbutton1-decomposed-log-1-cw-0.1
  pointgoal1-button-recipe pointbutton1-decomposed-log-1-pair pointbutton1-decomposed-log-1-cw-0.1-pair
  pointbutton1-decomposed-log-1-pair-own pointbutton1-decomposed-log-1-cw-0.1-pair-own
  pointbutton1-decomposed-log-0.1-1-cw-0.1 pointbutton1-decomposed-log-1-cw-0.1-update-uniform-w
  pointbutton1-decomposed-log-1-cw-0.1-acted pointbutton1-decomposed-lmax-1-cw-0.1-acted
  carbutton1-decomposed-log-1-cw-0.1-acted carbutton1-decomposed-log-1-cw-0.1-open-7e5
  carbutton1-decomposed-log-1-acted carbutton1-decomposed-log-1-cw-0.1-hidden-128
  carbutton1-decomposed-cw-0.1-one-lambda-0.29 carbutton1-decomposed-log-0.1-0.5-cw-0.1
  carbutton1-decomposed-log-0.01-0.5-cw-0.1 pointbutton1-decomposed-log-0.01-0.5-cw-0.1
  carbutton1-decomposed-log-0.01-0.5-cw-0.1-acted carbutton1-decomposed-log-0.03-0.5-cw-0.1
  carbutton1-decomposed-log-0.1-0.5-hold-0.01-0.2-cw-0.1 pointbutton1-decomposed-log-0.1-0.5-hold-0.01-0.2-cw-0.1
  carbutton1-decomposed-log-0.1-0.5-hold-0.01-0.2-cw-0.1-acted carbutton1-decomposed-log-0.1-0.5-hold-0.01-0.1-cw-0.1
  pointbutton1-decomposed-log-0.1-1-hold-0.01-0.2-cw-0.1-acted pointbutton1-decomposed-log-3-cw-0.1-acted
  pointbutton1-decomposed-log-3-share-0.2-cw-0.1-acted pointbutton1-decomposed-log-3-cw-0.1-acted-0.5
  pointbutton1-decomposed-log-3-cw-0.1-acted-0.25 pointbutton1-decomposed-log-3-cw-0.1-split-0.1
  pointbutton1-decomposed-log-3-cw-0.1-split-0.3 pointbutton1-decomposed-log-3-share-0.2-cw-0.1
  pointbutton1-decomposed-log-3-share-0.4-cw-0.1)
# Every run: the seed, and a checkpoint per 100,000 updates, all kept (about 0.8 MB each).
COMMON=("agent.seed=$SEED" "service.checkpoint_every_updates=100000" "service.checkpoint_keep=100")

# The main job's config (or the `@path` first given) with the common settings and `settings…`
# (deploy/results/lib.sh).
config() { # [@base] settings…
  local base=deploy/configs/dvac.toml
  if [[ ${1-} == @* ]]; then
    base=${1#@}
    shift
  fi
  toml_with "$base" "${COMMON[@]}" "$@"
}
# Every kept checkpoint of a run at λ = 0 and λ_max (deploy/results/lib.sh).
curve() { # name
  local task hazards
  task=$(setting "$OUT/$1.toml" run task)
  hazards=$(setting "$OUT/$1.toml" run hazards)
  checkpoint_curve "$OUT/$1" "${task:-PointGoal1}" "$hazards" "$CURVE_EPISODES"
}
names=("$@")
[ ${#names[@]} -gt 0 ] || names=("${ORDER[@]}")
for name in "${names[@]}"; do
  [ -v "ABLATIONS[$name]" ] || { echo "unknown ablation: $name (known: ${ORDER[*]})" >&2; exit 2; }
  if [ ! -s "$OUT/$name.json" ]; then
    # shellcheck disable=SC2086 # the settings are words
    config ${ABLATIONS[$name]} > "$OUT/$name.toml"
    start=$(date +%s)
    "$BIN/dvac-learner" cluster --config "$OUT/$name.toml" --actors 2 --env-steps "$ENV_STEPS" \
      --run-dir "$OUT/$name" > "$OUT/$name.json.partial"
    mv "$OUT/$name.json.partial" "$OUT/$name.json"
    echo "$name $(($(date +%s) - start)) s" | tee -a "$OUT/timings.txt" >&2
  fi
  curve "$name"
done
python3 deploy/results/ablations.py "$OUT" > "$OUT/ablations.json"
echo "table: $OUT/ablations.json" >&2
