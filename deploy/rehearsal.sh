#!/usr/bin/env bash
# `make rehearsal`: the learner and REHEARSAL_ACTORS actors as separate hosts on one machine.
# Each runs in a Linux network namespace of its own, joined to a bridge in a switch namespace
# by a veth pair; the addresses (198.18.0.0/24, from the benchmarking range 198.18.0.0/15) exist
# only inside those namespaces, which have no route out, so no packet leaves the machine. gRPC
# runs over TLS with a CA and a learner certificate made for the run, and the actors present a
# bearer token. During training the actors' links get 50 ms ± 10 ms delay and 1 % loss each
# way, and one actor is cut off (its link down) for longer than `service.actor_timeout_s`, then
# healed. Everything is created by the script and removed at its end, on failure too.
#
# The delay and loss: `tc netem` on both ends of every actor's veth where the kernel has it
# ("faults":"netem"). Where it has not (sch_netem is not built into every kernel; this VM's
# lacks it), "faults":"relay+iptables": every actor reaches the learner through
# deploy/delay_relay.py in its own namespace, which delays each direction's bytes by the same
# 50 ± 10 ms (a stream delay: TCP's round trips on the relayed leg are not stretched), and
# iptables' `statistic` match drops 1 % of the packets leaving and entering the actor's veth
# (real packet loss, which TCP retransmits); the rules' counters give `measured_loss_percent`.
#
# Needs root and iproute2 (and openssl for the certificates; without netem, python3 and
# iptables, which it installs from Debian's packages when missing). Where namespaces cannot be
# made it fails with one line saying so. Its last stdout line:
#   {"rehearsal":"done","hosts":…,"tls":true,"faults":…,"partitions":…,"env_steps":…,
#    "transitions_acked":…,"lost":…,"reconnects":…,"weights_p50_ms":…, …}
# `lost` (acknowledged transitions the learner did not accept from that actor) must be 0 and the
# learner must reach its budget; the script exits 1 otherwise.
#
# Env: REHEARSAL_ACTORS (2), REHEARSAL_ENV_STEPS (300000: about a minute of training on 2 cores, past the partition), REHEARSAL_ACTOR_TIMEOUT_S (4),
# REHEARSAL_PARTITION_S (3 × the timeout), REHEARSAL_DELAY_MS (50), REHEARSAL_JITTER_MS (10),
# REHEARSAL_LOSS_PERCENT (1), OUT (runs/rehearsal), BIN (target/release).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=deploy/results/lib.sh
source deploy/results/lib.sh
ACTORS=${REHEARSAL_ACTORS:-2}
ENV_STEPS=${REHEARSAL_ENV_STEPS:-300000}
TIMEOUT_S=${REHEARSAL_ACTOR_TIMEOUT_S:-4}
PARTITION_S=${REHEARSAL_PARTITION_S:-$((3 * TIMEOUT_S))}
DELAY_MS=${REHEARSAL_DELAY_MS:-50}
JITTER_MS=${REHEARSAL_JITTER_MS:-10}
LOSS=${REHEARSAL_LOSS_PERCENT:-1}
OUT=${OUT:-runs/rehearsal}
BIN=${BIN:-target/release}
export RUST_LOG=${RUST_LOG:-warn}

fail() { echo "rehearsal: $*" >&2; exit 2; }
for n in "$ACTORS" "$ENV_STEPS" "$TIMEOUT_S" "$PARTITION_S" "$DELAY_MS" "$JITTER_MS"; do
  [[ $n =~ ^[0-9]+$ ]] || fail "not a whole number: $n"
done
[[ $LOSS =~ ^[0-9]+(\.[0-9]+)?$ ]] || fail "not a percentage: $LOSS"
[ "$ACTORS" -ge 2 ] && [ "$ACTORS" -le 8 ] || fail "REHEARSAL_ACTORS must be 2 to 8 (one is partitioned)"
[ "$PARTITION_S" -gt "$TIMEOUT_S" ] || fail "the partition ($PARTITION_S s) must outlast actor_timeout_s ($TIMEOUT_S s)"
[ "$(id -u)" = 0 ] || fail "needs root to make network namespaces (ip netns); run it as root"
command -v ip > /dev/null || fail "needs iproute2 (ip, tc)"
command -v tc > /dev/null || fail "needs iproute2's tc"
command -v openssl > /dev/null || fail "needs openssl for the run's certificates"
for bin in dvac-learner dvac-actor; do
  [ -x "$BIN/$bin" ] || fail "$BIN/$bin is missing: build the release binaries first (make build)"
done

tag=dvr$$
switch=$tag-sw
learner_ns=$tag-l
actor_ns() { echo "$tag-a$1"; }
pids=()
cleanup() {
  local p ns
  for p in "${pids[@]}"; do
    kill -9 "$p" 2> /dev/null || true
    wait "$p" 2> /dev/null || true # reaped here, so that bash does not report each one Killed
  done
  for ns in "$switch" "$learner_ns" $(for i in $(seq 1 "$ACTORS"); do actor_ns "$i"; done); do
    ip netns del "$ns" 2> /dev/null || true
  done
}
trap cleanup EXIT

# The switch: a bridge in a namespace of its own, so the machine's own namespace is untouched.
err=$(ip netns add "$switch" 2>&1) || fail "cannot create network namespaces (ip netns add: $err)"
ip netns exec "$switch" ip link add br0 type bridge
ip netns exec "$switch" ip link set br0 up
# A host: namespace, a veth pair (eth0 inside, p<k> on the bridge), its address, no route out.
host() { # namespace k address
  ip netns add "$1"
  ip netns exec "$switch" ip link add "p$2" type veth peer name eth0 netns "$1"
  ip netns exec "$switch" ip link set "p$2" master br0 up
  ip netns exec "$1" ip addr add "$3/24" dev eth0
  ip netns exec "$1" ip link set eth0 up
  ip netns exec "$1" ip link set lo up
}
learner_ip=198.18.0.1
actor_ip() { echo "198.18.0.$((10 + $1))"; }
host "$learner_ns" 0 "$learner_ip"
for i in $(seq 1 "$ACTORS"); do host "$(actor_ns "$i")" "$i" "$(actor_ip "$i")"; done

# Which faults this kernel can inject (see the header).
netem=false netem_why=
if err=$(ip netns exec "$switch" tc qdisc add dev p1 root netem delay 1ms 2>&1); then
  ip netns exec "$switch" tc qdisc del dev p1 root
  netem=true
else
  netem_why=$err
  echo "rehearsal: no netem on this kernel ($err): the delay is a relay's, the loss iptables'" >&2
  command -v python3 > /dev/null || fail "needs python3 for the delay relay (this kernel has no netem)"
  if ! command -v iptables-legacy > /dev/null && ! command -v iptables > /dev/null; then
    echo "rehearsal: installing iptables (Debian's package) for the loss" >&2
    apt_log=$(mktemp)
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends iptables > "$apt_log" 2>&1 ||
      fail "needs iptables for the loss (this kernel has no netem) and could not install it; see $apt_log"
  fi
fi
IPT=$(command -v iptables-legacy || command -v iptables || true)

rm -rf "$OUT"
mkdir -p "$OUT/tls"
# A CA for the run and the learner's certificate, for the name `learner` and its address.
(
  cd "$OUT/tls"
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout ca.key -out ca.pem \
    -days 1 -subj "/CN=dvac rehearsal CA" 2> /dev/null
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -keyout learner.key -out learner.csr \
    -subj "/CN=learner" 2> /dev/null
  printf 'subjectAltName=DNS:learner,IP:%s\nbasicConstraints=critical,CA:FALSE\nextendedKeyUsage=serverAuth\n' \
    "$learner_ip" > learner.ext
  openssl x509 -req -in learner.csr -CA ca.pem -CAkey ca.key -CAcreateserial -out learner.pem -days 1 \
    -extfile learner.ext 2> /dev/null
)
head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$OUT/token"
chmod 600 "$OUT/token" "$OUT/tls/"*.key

toml_with deploy/configs/smoke.toml "run.env_steps=$ENV_STEPS" "service.actor_timeout_s=$TIMEOUT_S.0" \
  "service.shared_memory=false" "service.checkpoint_every_updates=2000" > "$OUT/learner.toml"

start=$(date +%s)
ip netns exec "$learner_ns" "$BIN/dvac-learner" serve --config "$OUT/learner.toml" \
  --grpc-addr "$learner_ip:50051" --metrics-addr "$learner_ip:9100" --checkpoint-dir "$OUT/checkpoints" \
  --auth-token-file "$OUT/token" --tls-cert "$OUT/tls/learner.pem" --tls-key "$OUT/tls/learner.key" \
  > "$OUT/learner.out" 2> "$OUT/learner.log" &
learner_pid=$!
pids+=("$learner_pid")
for _ in $(seq 1 600); do
  grep -q '"listening"' "$OUT/learner.out" 2> /dev/null && break
  kill -0 "$learner_pid" 2> /dev/null || fail "the learner exited at start; see $OUT/learner.log"
  sleep 0.1
done
grep -q '"listening"' "$OUT/learner.out" || fail "the learner did not start listening; see $OUT/learner.log"
grep -q '"grpc":"https://' "$OUT/learner.out" || fail "the learner is not serving TLS"

# Without netem every actor reaches the learner through a delay relay in its own namespace (on
# its loopback; the certificate is checked against the name `learner` either way).
relay_pids=()
learner_url="https://$learner_ip:50051"
if [ "$netem" = false ]; then
  learner_url="https://127.0.0.1:50051"
  for i in $(seq 1 "$ACTORS"); do
    ip netns exec "$(actor_ns "$i")" python3 deploy/delay_relay.py 127.0.0.1:50051 "$learner_ip:50051" \
      "$DELAY_MS" "$JITTER_MS" > "$OUT/relay-$i.out" 2>&1 &
    relay_pids+=($!)
    pids+=($!)
  done
  for i in $(seq 1 "$ACTORS"); do
    for _ in $(seq 1 100); do grep -q listening "$OUT/relay-$i.out" 2> /dev/null && break; sleep 0.1; done
    grep -q listening "$OUT/relay-$i.out" || fail "the delay relay of actor $i did not start; see $OUT/relay-$i.out"
  done
fi

actor_pids=()
for i in $(seq 1 "$ACTORS"); do
  ip netns exec "$(actor_ns "$i")" "$BIN/dvac-actor" run --learner "$learner_url" --tls-domain learner \
    --tls-ca "$OUT/tls/ca.pem" --auth-token-file "$OUT/token" --actor-id "$i" --transport grpc \
    --metrics-addr "$(actor_ip "$i"):9200" --backoff-max-s 1 > "$OUT/actor-$i.out" 2> "$OUT/actor-$i.log" &
  actor_pids+=($!)
  pids+=($!)
done

# The learner's metrics, read from inside its namespace (nothing outside can reach it).
metric() { # name
  ip netns exec "$learner_ns" python3 - "$learner_ip" "$1" << 'PY'
import sys, urllib.request
text = urllib.request.urlopen(f"http://{sys.argv[1]}:9100/metrics", timeout=5).read().decode()
print(sum(float(l.rsplit(" ", 1)[1]) for l in text.splitlines()
          if l.startswith(sys.argv[2]) and (l[len(sys.argv[2])] in " {")))
PY
}
wait_metric() { # name at-least timeout-s
  local end=$(($(date +%s) + $3)) v
  while [ "$(date +%s)" -lt "$end" ]; do
    v=$(metric "$1" 2> /dev/null || echo 0)
    python3 -c "import sys; sys.exit(0 if float(sys.argv[1]) >= float(sys.argv[2]) else 1)" "$v" "$2" && return 0
    kill -0 "$learner_pid" 2> /dev/null || return 1
    sleep 1
  done
  return 1
}
wait_metric dvac_updates_total 1 180 || fail "training did not start within 180 s; see $OUT/*.log"

# The faults on every actor's link, both ways: netem, or the relays' delay and iptables' loss.
if [ "$netem" = true ]; then
  faults=netem
  for i in $(seq 1 "$ACTORS"); do
    ip netns exec "$switch" tc qdisc add dev "p$i" root netem delay "${DELAY_MS}ms" "${JITTER_MS}ms" loss "$LOSS%"
    ip netns exec "$(actor_ns "$i")" tc qdisc add dev eth0 root netem delay "${DELAY_MS}ms" "${JITTER_MS}ms" loss "$LOSS%"
  done
else
  faults=relay+iptables
  probability=$(python3 -c "import sys; print(float(sys.argv[1]) / 100)" "$LOSS")
  for i in $(seq 1 "$ACTORS"); do
    # A counting rule, then the drop, each way on the veth (the relay's loopback leg is spared).
    for rule in "OUTPUT -o eth0" "INPUT -i eth0"; do
      # shellcheck disable=SC2086 # chain and interface are words
      ip netns exec "$(actor_ns "$i")" "$IPT" -A $rule
      # shellcheck disable=SC2086
      ip netns exec "$(actor_ns "$i")" "$IPT" -A $rule -m statistic --mode random --probability "$probability" -j DROP
    done
    kill -USR1 "${relay_pids[$((i - 1))]}"
  done
fi
sleep 5
# The partition: the last actor's link goes down for PARTITION_S, then comes back.
gone_before=$(metric dvac_actors_gone_total 2> /dev/null) ||
  fail "the learner reached its budget before the partition: raise REHEARSAL_ENV_STEPS"
ip netns exec "$switch" ip link set "p$ACTORS" down
partition_at=$(($(date +%s) - start))
sleep "$PARTITION_S"
gone_during=$(metric dvac_actors_gone_total 2> /dev/null) ||
  fail "the learner reached its budget before the partition healed: raise REHEARSAL_ENV_STEPS"
ip netns exec "$switch" ip link set "p$ACTORS" up
partitions=1

# Training to its budget: the learner exits, and the actors after it.
while kill -0 "$learner_pid" 2> /dev/null; do
  [ $(($(date +%s) - start)) -lt 1800 ] || fail "the learner did not reach its budget in 30 minutes"
  sleep 1
done
wait "$learner_pid" || fail "the learner failed; see $OUT/learner.log"
for p in "${actor_pids[@]}"; do
  for _ in $(seq 1 300); do kill -0 "$p" 2> /dev/null || break; sleep 0.1; done
  kill -0 "$p" 2> /dev/null && kill -TERM "$p"
  wait "$p" || true
done
seconds=$(($(date +%s) - start))
# Packets the loss rules saw and dropped, over every actor's veth (netem keeps no such count).
seen=0 dropped=0
if [ "$netem" = false ]; then
  for i in $(seq 1 "$ACTORS"); do
    for chain in OUTPUT INPUT; do
      read -r s d < <(ip netns exec "$(actor_ns "$i")" "$IPT" -L "$chain" -v -x -n |
        awk 'NR > 2 { if ($3 == "DROP") d += $1; else s += $1 } END { print s + 0, d + 0 }')
      seen=$((seen + s))
      dropped=$((dropped + d))
    done
  done
fi

python3 - "$OUT" "$ACTORS" "$ENV_STEPS" "$faults" "$netem_why" "$partitions" "$PARTITION_S" "$TIMEOUT_S" \
  "$partition_at" "$gone_before" "$gone_during" "$seconds" "$DELAY_MS" "$JITTER_MS" "$LOSS" "$seen" "$dropped" << 'PY'
import json, statistics, sys
from pathlib import Path
(out, actors, budget, faults, netem_why, partitions, partition_s, timeout_s, partition_at,
 gone_before, gone_during, seconds, delay, jitter, loss, seen, dropped) = sys.argv[1:]
seen, dropped = int(seen), int(dropped)
out, actors = Path(out), int(actors)

def last(path, key):
    for line in reversed(path.read_text().splitlines()):
        if line.startswith("{"):
            v = json.loads(line)
            if key in v:
                return v
    raise SystemExit(f"rehearsal: no summary line in {path}")

learner = last(out / "learner.out", "learner")
accepted = dict(learner["per_actor_transitions"])
reports = [last(out / f"actor-{i}.out", "actor") for i in range(1, actors + 1)]
lost = sum(max(0, r["transitions_acked"] - accepted.get(r["actor_id"], 0)) for r in reports)
p50s = [r["weights_latency_p50_ms"] for r in reports if r.get("weights_latency_p50_ms") is not None]
line = {
    "rehearsal": "done", "hosts": actors + 1, "tls": True, "faults": faults, "netem": faults == "netem",
    "netem_missing": netem_why or None,
    "delay_ms": int(delay), "jitter_ms": int(jitter), "loss_percent": float(loss),
    "packets_seen": seen if faults != "netem" else None, "packets_dropped": dropped if faults != "netem" else None,
    "measured_loss_percent": round(100 * dropped / seen, 3) if seen else None,
    "partitions": int(partitions), "partition_s": int(partition_s), "actor_timeout_s": int(timeout_s),
    "partition_at_s": int(partition_at),
    "actors_gone_during_partition": int(float(gone_during) - float(gone_before)),
    "env_steps": learner["env_steps"], "budget": int(budget), "budget_reached": learner["budget_reached"],
    "updates": learner["updates"],
    "transitions_acked": sum(r["transitions_acked"] for r in reports), "lost": lost,
    "reconnects": sum(r["reconnects"] for r in reports),
    "weights_p50_ms": statistics.median(p50s) if p50s else None,
    "weights_p99_ms": max((r["weights_latency_p99_ms"] for r in reports if r.get("weights_latency_p99_ms") is not None),
                          default=None),
    "actors": [{k: r.get(k) for k in ("actor_id", "reason", "transitions_acked", "reconnects",
                                         "weights_latency_p50_ms", "weights_latency_p99_ms")} for r in reports],
    "seconds": int(seconds),
}
print(json.dumps(line, separators=(",", ":")))
sys.exit(0 if lost == 0 and learner["budget_reached"] else 1)
PY
