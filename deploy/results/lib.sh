# Helpers for the experiment scripts under deploy/results/ (sourced, not run).

# Prints the TOML file `base` with `section.key=value` settings (the section may be dotted, as
# in `agent.lambda_prior.lambda_max`; values are TOML, without spaces): a key the file sets in
# its section is replaced there, any other is added right under its section's header. When a
# key is set twice the later setting wins. A setting whose section the file lacks is an error,
# unless that section is a table inside one the file has: it is then added at the file's end.
toml_with() { # base settings…
  local base=$1
  shift
  local settings=("$@") tmp
  tmp=$(mktemp)
  awk -v settings="${settings[*]}" '
    BEGIN { n = split(settings, kv, " "); for (i = 1; i <= n; i++) { split(kv[i], p, "="); want[p[1]] = p[2] } }
    /^\[/ { section = substr($0, 2, index($0, "]") - 2) }
    $2 == "=" && ((section "." $1) in want) { print $1 " = " want[section "." $1]; next }
    { print }
  ' "$base" > "$tmp"
  # Second pass: add the keys the first did not find, under their section's header, the last
  # setting first so that an earlier one of the same key finds it there and is dropped.
  local kv key i
  for ((i = ${#settings[@]} - 1; i >= 0; i--)); do
    kv=${settings[i]}
    key=${kv%%=*}
    awk -v section="${key%.*}" -v key="${key##*.}" '
      /^\[/ { in_section = (substr($0, 2, index($0, "]") - 2) == section) }
      in_section && $1 == key && $2 == "=" { found = 1 }
      END { exit found ? 0 : 1 }
    ' "$tmp" && continue
    # A section's header, maybe with a comment after it.
    local section=${key%.*}
    local header="^\\[${section}\\][[:space:]]*(#.*)?$"
    if ! grep -qE "$header" "$tmp"; then
      # A table inside a section the file has (e.g. [agent.update_lambda_prior]) is added at
      # its end; a missing top-level section is a typo.
      local parent="^\\[${section%.*}\\][[:space:]]*(#.*)?$"
      if [[ $section != *.* ]] || ! grep -qE "$parent" "$tmp"; then
        echo "toml_with: $base has no section [$section] for $kv" >&2
        rm -f "$tmp"
        return 2
      fi
      printf '\n[%s]\n' "$section" >> "$tmp"
    fi
    awk -v header="$header" -v line="${key##*.} = ${kv#*=}" '{ print } $0 ~ header { print line }' \
      "$tmp" > "$tmp.next"
    mv "$tmp.next" "$tmp"
  done
  cat "$tmp"
  rm -f "$tmp"
}

# Whether a run restarted on the checkpoint root `checkpoints` resumes its training: `LATEST`
# names a checkpoint past update 0. A start that failed before its first checkpoint leaves no
# `LATEST`; one whose actors never came up (so no update ran) leaves its shutdown's checkpoint at
# update 0, and resuming from that is a fresh start. (A second checkpoint at one update count is
# named `ckpt-<updates>-<n>`.)
resumes_training() { # checkpoints
  local latest
  latest=$(cat "$1/LATEST" 2> /dev/null) || return 1
  [[ $latest =~ ^ckpt-0*[1-9][0-9]*(-[0-9]+)?$ ]]
}

# A TOML file without the keys `section.key…` (the lines that set them).
toml_drop() { # file section.key…
  local file=$1
  shift
  awk -v keys="$*" '
    BEGIN { n = split(keys, k, " "); for (i = 1; i <= n; i++) drop[k[i]] = 1 }
    /^\[/ { section = substr($0, 2, index($0, "]") - 2) }
    $2 == "=" && ((section "." $1) in drop) { next }
    { print }
  ' "$file"
}

# The value of `key` in section `section` of a TOML file (comments and quotes dropped).
setting() { # toml section key
  awk -v section="$2" -v key="$3" '
    /^\[/ { in_section = (substr($0, 2, index($0, "]") - 2) == section) }
    in_section && $1 == key && $2 == "=" { v = $3; gsub(/"/, "", v); print v; exit }
  ' "$1"
}

# Every kept checkpoint of the run in `run` (its checkpoints/) at λ = 0 and λ_max, `episodes`
# episodes each (deterministic actions, the same layouts), appended to run/checkpoint-curve.jsonl
# as one JSON line per checkpoint in the fields of a `dvac-eval watch` point, oldest first: the
# evaluation curve the final frontier alone cannot show. A checkpoint already in the file is not
# evaluated again. Needs BIN (the release binaries).
checkpoint_curve() { # run task hazards episodes
  local run=$1 task=$2 hazards=$3 episodes=$4
  local curve=$run/checkpoint-curve.jsonl where=(--task "$task")
  [ -z "$hazards" ] || where+=(--hazards "$hazards")
  touch "$curve"
  local ckpt line
  for ckpt in $(ls -d "$run"/checkpoints/ckpt-* 2>/dev/null | sort); do
    grep -q "\"checkpoint\":\"$ckpt\"" "$curve" && continue
    line=$("$BIN/dvac-eval" frontier --checkpoint "$ckpt" "${where[@]}" --grid-points 2 --episodes "$episodes" \
      --out-dir "$run/curve/$(basename "$ckpt")" | tail -n 1)
    python3 -c 'import json, sys; d = json.loads(sys.argv[1])
print(json.dumps({"checkpoint": sys.argv[2], "updates": d["updates"], "env_steps": d["trained_env_steps"],
                  "lambdas": d["frontier"]}, separators=(",", ":")))' "$line" "$ckpt" >> "$curve"
  done
}
