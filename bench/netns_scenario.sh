#!/usr/bin/env bash
# The learner and its actors on a real (emulated) network: issue #22, item 8.
#
# Run as root on Linux, from the repository, with a release build:
#
#     sudo bench/netns_scenario.sh --bin target/release/magail --out /tmp/netns-run
#     sudo bench/netns_scenario.sh --bin target/release/magail --scenarios b,c --iterations 6
#
# Not run by .ci/run: it needs root, takes ≈ 15 min on 2 cores (a,b,c,d), and its throughput
# figures are timing-sensitive (run it on a quiet machine, at normal priority). Where network
# namespaces, /dev/net/tun or the tools below are missing it prints a SKIP banner and exits 77,
# never 0.
#
# What it builds (everything lives inside network namespaces it creates and deletes on exit;
# the host's own interfaces, addresses and routes are never touched):
#
#   NS-l  learner host   10.77.0.1/24  ──veth── NS-r router 10.77.0.254
#   NS-aK actor host K   10.77.K.2/24  ──veth── NS-r router 10.77.K.254     (K = 1..--actors)
#
# The router forwards between the hosts; policy routing sends both directions of each
# learner–actor link through its own TUN device served by bench/netem_tun.py, which delays every
# packet by --delay-ms (25 ms each way: 50 ms RTT) and drops --loss of them (1 %), the
# userspace equivalent of `tc qdisc add ... netem delay 25ms loss 1%` (this machine's kernel has
# no sch_netem). A partition is that forwarder dropping everything (like `netem loss 100%`):
# packets vanish silently, the way a real partition looks to TCP. The learner serves TLS
# (a CA and a certificate for 10.77.0.1 and 127.0.0.1 made with openssl) and requires the
# token (MAGAIL_TOKEN); standalone `magail actor`s join it with --tls-ca and the token.
#
# --actor-args "..." adds arguments to every `magail actor` (e.g. "--compress").
# --sysctl KEY=VALUE (repeatable) sets a per-namespace sysctl in the learner and actor hosts,
# e.g. net.ipv4.tcp_slow_start_after_idle=0 (the host's own settings are untouched).
# Scenarios (--scenarios, any of n,a,v,b,c,d; default a,b,c,d):
#   n  the network alone: each link's round trip, a cut and a heal (seconds; no magail)
#   a  loopback baseline: learner and actors in one namespace on 127.0.0.1 (TLS + token)
#   v  the routed veth network without impairment (the forwarders' own cost)
#   b  50 ms RTT + 1 % loss on every link
#   c  as b, then one actor cut off for --partition seconds (30) and healed
#   d  as b, then the learner cut off from every actor for --partition seconds and healed
# Each runs `magail learner --preset quick` ([bc] epochs = 1) for --iterations GAIL iterations
# (--partition-iterations, 12, for c and d)
# and checks, at every phase and at the end, that no accepted episode is lost or counted twice:
# the learner's magail_trajectories_accepted_total equals the episodes its iterations trained
# (metrics.jsonl) once training is over (in between, the difference is the batch being filled,
# 0..batch_episodes), versions follow 1..N without a gap or repeat, no DUPLICATE rejection, and
# no actor counts more accepted acknowledgements than the learner accepted from it overall.
# c and d also require training to go on by itself after the heal (more episodes accepted and
# iterations finished, each actor contributing again) within --recover-timeout seconds.
# Throughput: collection frames/s per iteration (episodes × frames / rollout_seconds of
# metrics.jsonl, the figure `magail bench pipeline` uses; the first iteration is a warm-up and
# left out) and iteration frames/s (the same over collection + critic + TRPO time); b's ratio
# to a must be ≥ 0.9 (--min-ratio). Exit status: 0 all checks passed, 1 a check failed,
# 2 usage, 77 skipped. A summary goes to OUT/summary.txt, every process's log to OUT/.
set -uo pipefail

SKIP=77
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
BIN=target/release/magail
OUT=
SCENARIOS=a,b,c,d
ITERATIONS=8
PART_ITERATIONS=12
ACTORS=2
LOCKSTEP=4
DELAY_MS=25
LOSS=0.01
PARTITION=30
RECOVER_TIMEOUT=180
MIN_RATIO=0.9
ACTOR_ARGS=
SYSCTLS=
PREFIX=mgns$$

usage() { sed -n '2,45p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
while [ $# -gt 0 ]; do
  case $1 in
    --bin) BIN=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --scenarios) SCENARIOS=$2; shift 2 ;;
    --iterations) ITERATIONS=$2; shift 2 ;;
    --partition-iterations) PART_ITERATIONS=$2; shift 2 ;;
    --actors) ACTORS=$2; shift 2 ;;
    --lockstep) LOCKSTEP=$2; shift 2 ;;
    --delay-ms) DELAY_MS=$2; shift 2 ;;
    --loss) LOSS=$2; shift 2 ;;
    --partition) PARTITION=$2; shift 2 ;;
    --recover-timeout) RECOVER_TIMEOUT=$2; shift 2 ;;
    --min-ratio) MIN_RATIO=$2; shift 2 ;;
    --actor-args) ACTOR_ARGS=$2; shift 2 ;;
    --sysctl) SYSCTLS="$SYSCTLS $2"; shift 2 ;;
    -h|--help) usage ;;
    *) echo "unknown argument $1" >&2; usage ;;
  esac
done

skip() {
  {
    echo "################################################################"
    echo "## SKIP: bench/netns_scenario.sh did not run: $*"
    echo "## (needs root, ip netns, /dev/net/tun, python3, openssl, curl)"
    echo "################################################################"
  } >&2
  exit $SKIP
}

[ "$(id -u)" = 0 ] || skip "not root"
for t in ip python3 openssl curl timeout; do
  command -v $t >/dev/null || skip "$t not found"
done
[ -c /dev/net/tun ] || skip "/dev/net/tun missing"
[ -x "$BIN" ] || { echo "no executable magail at $BIN (--bin)" >&2; exit 2; }
BIN=$(cd "$(dirname "$BIN")" && pwd)/$(basename "$BIN")
ip netns add ${PREFIX}-probe 2>/dev/null || skip "cannot create a network namespace (ip netns add)"
ip netns del ${PREFIX}-probe
[ -n "$OUT" ] || OUT=$(mktemp -d /tmp/netns-scenario.XXXXXX)
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
SUMMARY=$OUT/summary.txt
: > "$SUMMARY"
FAILED=0

NS_L=${PREFIX}-l
NS_R=${PREFIX}-r
PIDS=()

log() { echo "[$(date +%T)] $*" | tee -a "$SUMMARY" >&2; }
fail() { log "FAIL: $*"; FAILED=1; }
say() { echo "$*" | tee -a "$SUMMARY"; }

stop_pids() {
  local p
  for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null; done
  for p in "${PIDS[@]}"; do
    for _ in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.2; done
    kill -KILL "$p" 2>/dev/null
  done
  PIDS=()
}

net_down() {
  local ns
  for ns in $(ip netns list | awk '{print $1}' | grep "^${PREFIX}-"); do
    ip netns pids "$ns" 2>/dev/null | xargs -r kill -KILL 2>/dev/null
    ip netns del "$ns" 2>/dev/null
  done
}

cleanup() {
  stop_pids
  net_down
}
trap cleanup EXIT
trap 'log "interrupted"; exit 130' INT TERM

ns_a() { echo "${PREFIX}-a$1"; }

# host_up NS: create a learner or actor host namespace, loopback up, --sysctl settings applied.
host_up() {
  ip netns add "$1" || return 1
  ip -n "$1" link set lo up
  local kv
  for kv in $SYSCTLS; do ip netns exec "$1" sysctl -q -w "$kv" || return 1; done
}

# net_up DELAY_MS LOSS: the router, the learner host and ACTORS actor hosts, each actor link
# through its own netem_tun forwarder.
net_up() {
  local delay=$1 loss=$2 k ns
  host_up $NS_L && ip netns add $NS_R || return 1
  ip -n $NS_R link set lo up
  ip netns exec $NS_R sh -c 'echo 1 > /proc/sys/net/ipv4/ip_forward;
    echo 0 > /proc/sys/net/ipv4/conf/all/rp_filter; echo 0 > /proc/sys/net/ipv4/conf/default/rp_filter'
  # Created directly inside the namespaces: no interface ever appears in the host's.
  ip -n $NS_R link add rl type veth peer name eth0 netns $NS_L || return 1
  ip -n $NS_R addr add 10.77.0.254/24 dev rl
  ip -n $NS_R link set rl up
  ip -n $NS_L addr add 10.77.0.1/24 dev eth0
  ip -n $NS_L link set eth0 up
  ip -n $NS_L route add 10.77.0.0/16 via 10.77.0.254
  for k in $(seq "$ACTORS"); do
    ns=$(ns_a $k)
    host_up "$ns" || return 1
    ip -n $NS_R link add ra$k type veth peer name eth0 netns "$ns" || return 1
    ip -n $NS_R addr add 10.77.$k.254/24 dev ra$k
    ip -n $NS_R link set ra$k up
    ip -n "$ns" addr add 10.77.$k.2/24 dev eth0
    ip -n "$ns" link set eth0 up
    ip -n "$ns" route add 10.77.0.0/16 via 10.77.$k.254
    rm -f "$OUT/tun$k.ready"
    ip netns exec $NS_R timeout 7200 python3 "$HERE/netem_tun.py" --dev tun$k \
      --delay-ms "$delay" --loss "$loss" --seed $k --ready "$OUT/tun$k.ready" \
      >> "$OUT/netem-tun$k.log" 2>&1 &
    PIDS+=($!)
    for _ in $(seq 50); do [ -s "$OUT/tun$k.ready" ] && break; sleep 0.1; done
    [ -s "$OUT/tun$k.ready" ] || { log "netem_tun for link $k did not start"; return 1; }
    ip netns exec $NS_R sh -c "echo 0 > /proc/sys/net/ipv4/conf/tun$k/rp_filter"
    ip -n $NS_R link set tun$k txqueuelen 1000 up
    ip -n $NS_R route add default dev tun$k table $((100 + k))
    ip -n $NS_R rule add iif ra$k table $((100 + k))
    ip -n $NS_R rule add iif rl to 10.77.$k.0/24 table $((100 + k))
  done
  # The round trip of each link, measured before anything starts: TCP connects to a closed
  # port of the learner host (a SYN out, a RST back), median of 20.
  local rtt
  for k in $(seq "$ACTORS"); do
    rtt=$(ip netns exec "$(ns_a $k)" timeout 60 python3 - <<'EOF'
import socket, statistics, time
t = []
for _ in range(20):
    s = socket.socket()
    s.settimeout(5)
    t0 = time.monotonic()
    try:
        s.connect(("10.77.0.1", 9))
    except ConnectionRefusedError:
        t.append((time.monotonic() - t0) * 1000)
    except OSError:
        pass
    s.close()
print(f"{statistics.median(t):.1f}" if t else "none")
EOF
)
    say "  link a$k: round trip (TCP SYN -> RST, median of 20) ${rtt:-none} ms"
    [ "${rtt:-none}" != none ] || { log "link $k does not carry packets"; return 1; }
  done
}

tun_pid() { head -1 "$OUT/tun$1.ready"; }
cut_link() { kill -USR1 "$(tun_pid $1)"; }
heal_link() { kill -USR2 "$(tun_pid $1)"; }

# metric NS PORT NAME: one sample's value from a /metrics endpoint ("" when unreachable).
metric() {
  ip netns exec "$1" curl -s -m 2 "http://127.0.0.1:$2/metrics" 2>/dev/null |
    awk -v n="$3" '$1 == n { print $2; exit }'
}
lmetric() { metric $NS_L 9091 "$1"; }

# The trained episodes so far and the checks on metrics.jsonl (versions 1..N, no repeat).
jsonl_episodes() {
  python3 - "$1" <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
its = [r["iteration"] for r in rows]
vers = [r["version"] for r in rows]
ok = its == list(range(len(rows))) and vers == list(range(1, len(rows) + 1))
print(sum(r["episodes"] for r in rows), len(rows), "ok" if ok else f"BAD iterations {its} versions {vers}")
EOF
}

# check_accounting LABEL FINAL: accepted vs trained, duplicates, actors' acks.
check_accounting() {
  local label=$1 final=$2 acc dup trained n ok held k a sum=0
  acc=$(lmetric magail_trajectories_accepted_total)
  dup=$(metric $NS_L 9091 'magail_trajectories_rejected_total{reason="DUPLICATE"}')
  read -r trained n ok < <(jsonl_episodes "$RUN/run/metrics.jsonl" 2>/dev/null || echo "0 0 missing")
  for k in $(seq "$ACTORS"); do
    a=${ACTOR_ACCEPTED[$k]:-0}
    sum=$((sum + ${a%.*}))
  done
  acc=${acc%.*}
  held=$(( ${acc:-0} - trained ))
  say "  [$label] learner accepted ${acc:-?}, trained $trained in $n iterations (metrics.jsonl $ok), in the open batch $held, DUPLICATE ${dup:-?}, actors' accepted acks $sum"
  [ -n "$acc" ] || { fail "$label: learner /metrics unreachable"; return; }
  [ "$ok" = ok ] || fail "$label: metrics.jsonl iterations/versions not 0..N-1 / 1..N"
  [ "${dup%.*}" = 0 ] || fail "$label: DUPLICATE rejections"
  if [ "$final" = final ]; then
    [ "$held" = 0 ] || fail "$label: accepted $acc != trained $trained"
  else
    { [ "$held" -ge 0 ] && [ "$held" -le "$BATCH" ]; } || fail "$label: accepted - trained = $held outside 0..$BATCH"
  fi
  [ "$sum" -le "$acc" ] || fail "$label: actors count $sum accepted acks, the learner $acc"
}

# Latest /metrics readings of every actor (an actor's endpoint goes with it when it exits).
declare -A ACTOR_ACCEPTED ACTOR_RECONNECTS ACTOR_CONNECTED
poll_actors() {
  local k ns port v
  for k in $(seq "$ACTORS"); do
    if [ "$SCEN" = a ]; then ns=$NS_L; port=$((9100 + k)); else ns=$(ns_a $k); port=9100; fi
    v=$(metric "$ns" $port magail_actor_episodes_accepted_total); [ -n "$v" ] && ACTOR_ACCEPTED[$k]=$v
    v=$(metric "$ns" $port magail_actor_reconnects_total); [ -n "$v" ] && ACTOR_RECONNECTS[$k]=$v
    v=$(metric "$ns" $port magail_actor_connected); [ -n "$v" ] && ACTOR_CONNECTED[$k]=$v
  done
}

# wait_until SECONDS DESCRIPTION TEST...: poll (actors too) every second, bounded.
wait_until() {
  local secs=$1 what=$2 t0=$SECONDS; shift 2
  while ! "$@"; do
    poll_actors
    if [ $((SECONDS - t0)) -ge "$secs" ]; then fail "timed out after ${secs}s waiting for $what"; return 1; fi
    if ! kill -0 "$LEARNER_PID" 2>/dev/null; then fail "the learner exited while waiting for $what"; return 1; fi
    sleep 1
  done
  poll_actors
  return 0
}
version_at_least() { local v; v=$(lmetric magail_policy_version); [ -n "$v" ] && [ "${v%.*}" -ge "$1" ]; }
iterations_done() { local n; n=$(grep -c . "$RUN/run/metrics.jsonl" 2>/dev/null); [ "${n:-0}" -ge "$1" ]; }
accepted_above() { local a; a=$(lmetric magail_trajectories_accepted_total); [ -n "$a" ] && [ "${a%.*}" -gt "$1" ]; }
actor_accepted_above() { poll_actors; local a=${ACTOR_ACCEPTED[$1]:-0}; [ "${a%.*}" -gt "$2" ]; }

make_certs() {
  local d=$OUT/tls
  [ -s $d/server.pem ] && return 0
  mkdir -p $d
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 2 \
    -subj "/CN=magail netns test CA" -keyout $d/ca.key -out $d/ca.pem 2>>"$OUT/openssl.log" &&
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -subj "/CN=magail-learner" -keyout $d/server.key -out $d/server.csr 2>>"$OUT/openssl.log" &&
  printf 'basicConstraints=critical,CA:FALSE\nsubjectAltName=IP:10.77.0.1,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n' > $d/ext.cnf &&
  openssl x509 -req -in $d/server.csr -CA $d/ca.pem -CAkey $d/ca.key -CAcreateserial -days 2 \
    -extfile $d/ext.cnf -out $d/server.pem 2>>"$OUT/openssl.log"
}

# start SCENARIO: network (unless a), learner, actors; waits for policy version 1.
start() {
  SCEN=$1
  RUN=$OUT/$SCEN
  case $SCEN in c|d) ITERS=$PART_ITERATIONS ;; *) ITERS=$ITERATIONS ;; esac
  rm -rf "$RUN"; mkdir -p "$RUN"
  printf '[bc]\nepochs = 1\n' > "$RUN/bc1.toml"
  local listen url k ns maddr
  case $SCEN in
    a) host_up $NS_L || return 1
       listen=127.0.0.1:50051; url=https://127.0.0.1:50051 ;;
    v) net_up 0 0 || return 1; listen=10.77.0.1:50051; url=https://10.77.0.1:50051 ;;
    *) net_up "$DELAY_MS" "$LOSS" || return 1; listen=10.77.0.1:50051; url=https://10.77.0.1:50051 ;;
  esac
  ip netns exec $NS_L env MAGAIL_TOKEN="$TOKEN" timeout 3600 "$BIN" learner --preset quick \
    --config "$RUN/bc1.toml" --iterations "$ITERS" --run-dir "$RUN/run" --listen $listen \
    --metrics-addr 127.0.0.1:9091 --tls-cert "$OUT/tls/server.pem" --tls-key "$OUT/tls/server.key" \
    --serve-after-training 600 > "$RUN/learner.out" 2> "$RUN/learner.log" &
  LEARNER_PID=$!
  PIDS+=($LEARNER_PID)
  wait_until 60 "the learner's /metrics" version_at_least 0 || return 1
  BATCH=$(python3 -c "import json;print(json.load(open('$RUN/run/config.json'))['gail']['batch_episodes'])" 2>/dev/null || echo 8)
  for k in $(seq "$ACTORS"); do
    if [ "$SCEN" = a ]; then ns=$NS_L; maddr=127.0.0.1:$((9100 + k)); else ns=$(ns_a $k); maddr=127.0.0.1:9100; fi
    ACTOR_ACCEPTED[$k]=0; ACTOR_RECONNECTS[$k]=0; ACTOR_CONNECTED[$k]=0
    ip netns exec "$ns" env MAGAIL_TOKEN="$TOKEN" timeout 3600 "$BIN" actor --learner $url \
      --tls-ca "$OUT/tls/ca.pem" --name a$k --lockstep "$LOCKSTEP" --seed $k \
      --metrics-addr $maddr $ACTOR_ARGS > "$RUN/actor$k.out" 2> "$RUN/actor$k.log" &
    PIDS+=($!)
  done
  wait_until 600 "policy version 1 (setup + BC)" version_at_least 1
}

# finish: wait for the last iteration, check the accounting, stop everything.
finish() {
  wait_until $((ITERS * 120)) "$ITERS iterations" iterations_done "$ITERS"
  sleep 2
  poll_actors
  check_accounting "$SCEN end" final
  stop_pids
  net_down
}

# throughput SCENARIO: "collection_fps iteration_fps" over iterations 1.. of metrics.jsonl.
throughput() {
  python3 - "$OUT/$1/run/metrics.jsonl" <<'EOF'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()][1:]
fr = [r["episodes"] * r["mean_episode_frames"] for r in rows]
col = [f / r["rollout_seconds"] for f, r in zip(fr, rows)]
it = sum(r["rollout_seconds"] + r["critic_seconds"] + r["policy_seconds"] + r["global_refresh_seconds"] for r in rows)
print(f"{sum(fr) / sum(r['rollout_seconds'] for r in rows):.0f} {statistics.median(col):.0f} {min(col):.0f} {max(col):.0f} {sum(fr) / it:.0f} "
      + " ".join(f"{r['rollout_seconds']:.2f}" for r in rows))
EOF
}

report_throughput() {
  local t
  t=$(throughput "$1") || { fail "$1: no throughput"; return; }
  read -r c_all c_med c_min c_max it_fps per <<< "$t"
  say "  [$1] collection frames/s: $c_all overall, median $c_med (min $c_min, max $c_max); iteration frames/s $it_fps; rollout_seconds per iteration: $(cut -d' ' -f6- <<< "$t")"
  eval "TP_$1=$c_all; TPM_$1=$c_med; TI_$1=$it_fps"
}

partition() {
  local label=$1; shift
  local links=("$@") acc0 k t_heal
  wait_until $((ITERS * 120)) "iteration 2 before the partition" iterations_done 2 || return
  check_accounting "$SCEN before the partition" open
  # The cut comes while the learner collects and an actor holds a reservation (episodes on
  # their way): the harder moment for both accounting and recovery.
  local t_w=$SECONDS phase reserved
  while [ $((SECONDS - t_w)) -lt 300 ]; do
    phase=$(lmetric magail_phase); reserved=$(lmetric magail_batch_episodes_reserved)
    [ "${phase%.*}" = 2 ] && [ "${reserved%.*}" -gt 0 ] 2>/dev/null && break
    sleep 0.05
  done
  say "  [$SCEN] cut while the learner's phase is ${phase:-?} with ${reserved:-?} episode(s) reserved"
  acc0=$(lmetric magail_trajectories_accepted_total); acc0=${acc0%.*}
  local it0; it0=$(grep -c . "$RUN/run/metrics.jsonl")
  log "$SCEN: cutting $label for ${PARTITION}s (links ${links[*]}) at iteration $it0, accepted $acc0"
  for k in "${links[@]}"; do cut_link $k; done
  local t_cut=$SECONDS
  while [ $((SECONDS - t_cut)) -lt "$PARTITION" ]; do poll_actors; sleep 1; done
  local acc_mid it_mid
  acc_mid=$(lmetric magail_trajectories_accepted_total); acc_mid=${acc_mid%.*}
  it_mid=$(grep -c . "$RUN/run/metrics.jsonl")
  local acc_cut=()
  for k in "${links[@]}"; do acc_cut[$k]=${ACTOR_ACCEPTED[$k]%.*}; done
  say "  [$SCEN] during the ${PARTITION}s partition: learner accepted $acc0 -> $acc_mid, iterations $it0 -> $it_mid, connected actors $(lmetric magail_connected_actors)"
  for k in "${links[@]}"; do heal_link $k; done
  t_heal=$SECONDS
  log "$SCEN: healed"
  check_accounting "$SCEN at the heal" open
  # Training goes on by itself: every cut-off actor has an episode accepted again, the
  # learner finishes two more iterations.
  for k in "${links[@]}"; do
    if wait_until "$RECOVER_TIMEOUT" "actor a$k's next accepted episode after the heal" actor_accepted_above $k "${acc_cut[$k]}"; then
      say "  [$SCEN] actor a$k: first accepted episode $((SECONDS - t_heal)) s after the heal (reconnects ${ACTOR_RECONNECTS[$k]})"
    fi
  done
  if wait_until "$RECOVER_TIMEOUT" "two iterations after the heal" iterations_done $((it_mid + 2)); then
    say "  [$SCEN] two more iterations $((SECONDS - t_heal)) s after the heal"
  fi
  check_accounting "$SCEN after the heal" open
}

TOKEN=$(openssl rand -hex 24)
make_certs || { echo "openssl failed (see $OUT/openssl.log)" >&2; exit 1; }
say "netns scenario: $BIN, quick preset ([bc] epochs = 1), $ITERATIONS iterations, $ACTORS actors (lockstep $LOCKSTEP), links ${DELAY_MS} ms each way, loss $LOSS, partition ${PARTITION}s; TLS + token"
say "  load average at the start: $(cut -d' ' -f1-3 /proc/loadavg)"
net_down
for s in ${SCENARIOS//,/ }; do
  log "scenario $s (load average $(cut -d' ' -f1-3 /proc/loadavg))"
  if [ "$s" = n ]; then
    # The network alone: build it, measure each link's round trip, cut link 1, heal it.
    SCEN=n
    if net_up "$DELAY_MS" "$LOSS"; then
      cut_link 1
      ans=$(ip netns exec "$(ns_a 1)" timeout 4 bash -c 'exec 3<>/dev/tcp/10.77.0.1/9' 2>&1)
      if grep -q refused <<< "$ans"; then
        fail "n: link 1 still carries packets when cut"
      else
        say "  [n] link 1 cut: no answer within 4 s"
      fi
      heal_link 1
      ans=$(ip netns exec "$(ns_a 1)" timeout 4 bash -c 'exec 3<>/dev/tcp/10.77.0.1/9' 2>&1)
      grep -q refused <<< "$ans" &&
        say "  [n] link 1 healed: answers again" || fail "n: link 1 does not answer after the heal"
      # What TCP itself does on such a link: on one connection, after 3 s idle each time (as
      # between iterations), a snapshot's worth down (1.31 MB) and four quick episodes' worth
      # up (4 x 188 KB), five times; median seconds.
      ip netns exec $NS_L timeout 120 python3 -c '
import socket
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("10.77.0.1", 5999)); s.listen(1); c, _ = s.accept()
for _ in range(5):
    c.recv(1); c.sendall(b"x" * 1309568)
    n = 0
    while n < 4 * 188000:
        n += len(c.recv(1 << 20))
    c.sendall(b"k")
' &
      sleep 0.5
      ans=$(ip netns exec "$(ns_a 1)" timeout 120 python3 -c '
import socket, statistics, time
c = socket.create_connection(("10.77.0.1", 5999), timeout=30)
down, up = [], []
for _ in range(5):
    time.sleep(3)
    t0 = time.monotonic(); c.sendall(b"g"); n = 0
    while n < 1309568:
        n += len(c.recv(1 << 20))
    down.append(time.monotonic() - t0)
    time.sleep(3)
    t0 = time.monotonic(); c.sendall(b"y" * (4 * 188000)); c.recv(1)
    up.append(time.monotonic() - t0)
print(f"{statistics.median(down):.3f} s down (1.31 MB), {statistics.median(up):.3f} s up (752 KB); all down {[round(x, 3) for x in down]} up {[round(x, 3) for x in up]}")
' 2>&1)
      say "  [n] TCP on link 1 after 3 s idle: $ans"
    else
      fail "n: could not build the network"
    fi
    stop_pids; net_down
    for k in $(seq "$ACTORS"); do [ -f "$OUT/netem-tun$k.log" ] && tail -1 "$OUT/netem-tun$k.log" | sed "s/^/  [n] /" | tee -a "$SUMMARY"; done
    rm -f "$OUT"/netem-tun*.log
    continue
  fi
  if ! start "$s"; then fail "$s: could not start"; stop_pids; net_down; continue; fi
  case $s in
    a|v|b) ;;
    c) partition "actor a1" 1 ;;
    d) partition "the learner from every actor" $(seq "$ACTORS") ;;
    *) fail "unknown scenario $s" ;;
  esac
  finish
  for k in $(seq "$ACTORS"); do
    say "  [$s] actor a$k: accepted acks ${ACTOR_ACCEPTED[$k]:-?}, reconnects ${ACTOR_RECONNECTS[$k]:-?}"
  done
  report_throughput "$s"
  for k in $(seq "$ACTORS"); do [ -f "$OUT/netem-tun$k.log" ] && tail -1 "$OUT/netem-tun$k.log" | sed "s/^/  [$s] /" | tee -a "$SUMMARY"; done
  rm -f "$OUT"/netem-tun*.log
  say "  [$s] load average at the end: $(cut -d' ' -f1-3 /proc/loadavg)"
done
if [ -n "${TP_a:-}" ] && [ -n "${TP_b:-}" ]; then
  r=$(python3 -c "print(f'{$TP_b / $TP_a:.2f} {$TPM_b / $TPM_a:.2f} {$TI_b / $TI_a:.2f}')")
  read -r r_all r_med r_it <<< "$r"
  say "ratio b / a: collection frames/s $r_all overall, $r_med by median; iteration frames/s $r_it"
  python3 -c "import sys; sys.exit(0 if $r_all >= $MIN_RATIO else 1)" || fail "collection ratio $r_all below $MIN_RATIO"
fi
if [ $FAILED = 0 ]; then say "netns scenario: PASS"; else say "netns scenario: FAIL"; fi
exit $FAILED
