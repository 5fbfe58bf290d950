#!/usr/bin/env bash
# A multi-host trailerflock run on one Linux machine: one network namespace per "host".
#
#   sudo deploy/netns-testbed.sh [--delay-ms D] [--loss P] [--realtime RATE] [--t-max T]
#                                [--out DIR] [--agents N] [--scenario NAME|FILE]
#                                [--python PY] [--shaper auto|netem|proxy] [--tag TAG]
#
# Namespace TAG-r holds a bridge with 10.77.0.1/24 and runs the world (a Zenoh router,
# --listen tcp/10.77.0.1:7447). Namespaces TAG-a1..TAG-aN (10.77.0.11, .12, ...) each hold one
# veth link to that bridge and run agents (--connect tcp/10.77.0.1:PORT), robots dealt round-robin
# (N defaults to one namespace per robot). Nothing is created in the machine's own namespace:
# the 10.77.0.0/24 addresses exist only on links inside the namespaces this script creates.
#
# --delay-ms D adds D ms each way between agents and the world (round trip +2D): with netem
# where the kernel has it, else through deploy/delay_proxy.py in TAG-r. --loss P drops P % of
# packets each way (netem, else nftables `numgen random` rules in the agent namespaces). Zenoh
# runs over TCP here, so a dropped segment is retransmitted: loss adds delay, never lost messages.
#
# Writes DIR/summary.json, trajectory.npz, scenario.toml, testbed.json and logs/. Exit status:
# the world's (0 converged, 1 another outcome), 2 bad usage, 3 setup failure. Every process it
# started is killed and every namespace removed on exit, also when the run fails.
set -euo pipefail

SUBNET_PREFIX=10.77.0
ROUTER_IP=$SUBNET_PREFIX.1
WORLD_PORT=7447
PROXY_PORT=7448
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)

delay_ms=0
loss=0
realtime=""
t_max=""
out=""
agents=""
scenario=arrowhead
python=${TRAILERFLOCK_PYTHON:-python3}
shaper=auto
tag="tf$$"

usage() { sed -n '2,21s/^# \{0,1\}//p' "$0"; }
die() { echo "netns-testbed: $*" >&2; exit 3; }

while [[ $# -gt 0 ]]; do
  case $1 in
    --delay-ms) delay_ms=$2; shift 2 ;;
    --loss) loss=${2%\%}; shift 2 ;;
    --realtime) realtime=$2; shift 2 ;;
    --t-max) t_max=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --agents) agents=$2; shift 2 ;;
    --scenario) scenario=$2; shift 2 ;;
    --python) python=$2; shift 2 ;;
    --shaper) shaper=$2; shift 2 ;;
    --tag) tag=$2; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "netns-testbed: unknown option $1" >&2; usage >&2; exit 2 ;;
  esac
done

is_number() { [[ $1 =~ ^[0-9]+([.][0-9]+)?$ ]]; }
is_number "$delay_ms" || { echo "--delay-ms wants a number" >&2; exit 2; }
is_number "$loss" || { echo "--loss wants a percentage" >&2; exit 2; }
[[ -z $realtime ]] || is_number "$realtime" || { echo "--realtime wants a rate" >&2; exit 2; }
[[ $shaper =~ ^(auto|netem|proxy)$ ]] || { echo "--shaper: auto, netem or proxy" >&2; exit 2; }
[[ $tag =~ ^[a-z][a-z0-9]{0,9}$ ]] || { echo "--tag: 1-10 lowercase letters/digits" >&2; exit 2; }
[[ $(id -u) -eq 0 ]] || die "needs root (network namespaces): run with sudo"
command -v ip >/dev/null || die "needs ip (apt-get install iproute2)"
out=${out:-runs/netns-$(date +%Y%m%d-%H%M%S)}
mkdir -p "$out/logs"
out=$(cd "$out" && pwd)
python=$(command -v "$python") || die "no python interpreter $python (use --python)"
cli=("$python" -m trailerflock.experiment.cli)

# ------------------------------------------------------------------ cleanup (trap EXIT)
pids=()
agent_pids=()
namespaces=()
wait_gone() {  # wait_gone SECONDS PID...: until none of the PIDs runs, at most SECONDS
  local grace=$1 pid left
  shift
  for _ in $(seq "$(( grace * 10 ))"); do
    left=0
    for pid in "$@"; do kill -0 "$pid" 2>/dev/null && left=1; done
    [[ $left -eq 0 ]] && return 0
    sleep 0.1
  done
  return 1
}
# shellcheck disable=SC2317  # invoked by the EXIT trap
stop_pids() {  # stop_pids SECONDS PID...: SIGTERM, then SIGKILL what still runs after SECONDS
  local grace=$1 pid
  shift
  for pid in "$@"; do kill -TERM "$pid" 2>/dev/null || true; done
  wait_gone "$grace" "$@" || true
  for pid in "$@"; do kill -KILL "$pid" 2>/dev/null || true; done
}
# shellcheck disable=SC2317
cleanup() {
  local rc=$? pid ns
  trap - EXIT INT TERM
  # the world first: it writes its files and tells the agents to stop; then everything else
  [[ -n ${world_pid:-} ]] && stop_pids 15 "$world_pid"
  [[ ${#pids[@]} -gt 0 ]] && stop_pids 5 "${pids[@]}"
  for ns in "${namespaces[@]}"; do
    # anything still inside a namespace of ours was started by this script
    for pid in $(ip netns pids "$ns" 2>/dev/null); do kill -KILL "$pid" 2>/dev/null || true; done
    ip netns del "$ns" 2>/dev/null || true
  done
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# ------------------------------------------------------------------ scenario
run_id="netns-$(date +%Y%m%d-%H%M%S)-$$"
scenario_file=$out/scenario.toml
overrides=()
[[ -n $t_max ]] && overrides=(--t-max "$t_max")
"$python" "$HERE/resolve_scenario.py" "$scenario" "${overrides[@]}" >"$scenario_file" \
  2>"$out/logs/scenario.log" || die "cannot resolve scenario $scenario: $(cat "$out/logs/scenario.log")"
# robot ids, in order, from the resolved file
mapfile -t ids < <(sed -n 's/^id = "\(.*\)"$/\1/p' "$scenario_file")
n_robots=${#ids[@]}
agents=${agents:-$n_robots}
[[ $agents =~ ^[0-9]+$ && $agents -ge 1 && $agents -le $n_robots && $agents -le 200 ]] \
  || { echo "--agents wants 1..$n_robots" >&2; exit 2; }

# ------------------------------------------------------------------ namespaces and links
rns=$tag-r
ns_add() { ip netns add "$1" || die "cannot create network namespace $1"; namespaces+=("$1"); }
ns_add "$rns"
ip -n "$rns" link set lo up
ip -n "$rns" link add br0 type bridge || die "cannot create a bridge"
ip -n "$rns" addr add "$ROUTER_IP/24" dev br0
ip -n "$rns" link set br0 up
for h in $(seq "$agents"); do
  ns=$tag-a$h
  ns_add "$ns"
  ip link add name eth0 netns "$ns" type veth peer name "p$h" netns "$rns" \
    || die "cannot create a veth pair"
  ip -n "$rns" link set "p$h" master br0 up
  ip -n "$ns" link set lo up
  ip -n "$ns" addr add "$SUBNET_PREFIX.$((10 + h))/24" dev eth0
  ip -n "$ns" link set eth0 up
done

# ------------------------------------------------------------------ delay and loss
has_netem() {
  ip -n "$tag-a1" link add tfprobe type dummy 2>/dev/null || return 1
  local ok=1
  ip netns exec "$tag-a1" tc qdisc add dev tfprobe root netem delay 1ms 2>/dev/null && ok=0
  ip -n "$tag-a1" link del tfprobe
  return $ok
}
shaping=none
if [[ $delay_ms != 0 || $loss != 0 ]]; then
  if [[ $shaper == netem ]] || { [[ $shaper == auto ]] && command -v tc >/dev/null && has_netem; }
  then
    shaping=netem
    netem=(netem)
    [[ $delay_ms != 0 ]] && netem+=(delay "${delay_ms}ms")
    [[ $loss != 0 ]] && netem+=(loss "${loss}%")
    for h in $(seq "$agents"); do  # both directions: agent egress and bridge-port egress
      ip netns exec "$tag-a$h" tc qdisc add dev eth0 root "${netem[@]}" || die "netem failed"
      ip netns exec "$rns" tc qdisc add dev "p$h" root "${netem[@]}" || die "netem failed"
    done
  else
    shaping=proxy
    if [[ $loss != 0 ]]; then
      command -v nft >/dev/null || die "loss without netem needs nft (apt-get install nftables)"
      cut=$(awk -v p="$loss" 'BEGIN { printf "%d", p * 100 + 0.5 }')  # out of 10000
      for h in $(seq "$agents"); do
        ip netns exec "$tag-a$h" nft -f - <<EOF || die "nftables rules failed"
table inet trailerflock_loss {
  chain in { type filter hook input priority 0; policy accept;
    iifname "eth0" numgen random mod 10000 < $cut drop; }
  chain out { type filter hook output priority 0; policy accept;
    oifname "eth0" numgen random mod 10000 < $cut drop; }
}
EOF
      done
    fi
  fi
fi

# ------------------------------------------------------------------ processes
wait_line() {  # wait_line FILE PATTERN PID SECONDS
  for _ in $(seq "$(( $4 * 20 ))"); do
    grep -q "$2" "$1" 2>/dev/null && return 0
    kill -0 "$3" 2>/dev/null || return 1
    sleep 0.05
  done
  return 1
}

world_args=(world --run-id "$run_id" --scenario "$scenario_file" --out "$out" --quiet
            --listen "tcp/$ROUTER_IP:$WORLD_PORT")
agent_flags=()
if [[ -n $realtime ]]; then world_args+=(--realtime "$realtime"); agent_flags+=(--realtime); fi
ip netns exec "$rns" "${cli[@]}" "${world_args[@]}" >"$out/logs/world.log" 2>&1 &
world_pid=$!
pids+=("$world_pid")
wait_line "$out/logs/world.log" '^READY' "$world_pid" 120 \
  || { cat "$out/logs/world.log" >&2; die "the world did not start"; }

connect_port=$WORLD_PORT
if [[ $shaping == proxy && $delay_ms != 0 ]]; then
  ip netns exec "$rns" "$python" "$HERE/delay_proxy.py" --listen "$ROUTER_IP:$PROXY_PORT" \
    --upstream "$ROUTER_IP:$WORLD_PORT" --delay-ms "$delay_ms" >"$out/logs/proxy.log" 2>&1 &
  pids+=("$!")
  wait_line "$out/logs/proxy.log" '^LISTENING' "$!" 30 || die "the delay proxy did not start"
  connect_port=$PROXY_PORT
fi

cat >"$out/testbed.json" <<EOF
{"run_id": "$run_id", "hosts": $agents, "router": "$ROUTER_IP", "world_port": $WORLD_PORT,
 "connect": "tcp/$ROUTER_IP:$connect_port", "delay_ms": $delay_ms, "loss_percent": $loss,
 "shaping": "$shaping", "realtime": ${realtime:-null}}
EOF
echo "netns-testbed: run $run_id, world in $rns at $ROUTER_IP:$WORLD_PORT, $agents agent hosts," \
  "delay ${delay_ms} ms, loss ${loss} % ($shaping)" >&2

for i in "${!ids[@]}"; do
  h=$(( i % agents + 1 ))
  ip netns exec "$tag-a$h" "${cli[@]}" agent --run-id "$run_id" --id "${ids[$i]}" \
    --scenario "$scenario_file" --connect "tcp/$ROUTER_IP:$connect_port" "${agent_flags[@]}" \
    >"$out/logs/agent-${ids[$i]}.log" 2>&1 &
  pids+=("$!")
  agent_pids+=("$!")
done

set +e
wait "$world_pid"
world_rc=$?
set -e
wait_gone 10 "${agent_pids[@]}" || true  # agents stop by themselves once the world announced the end
[[ -f $out/summary.json ]] || { tail -n 20 "$out/logs/world.log" >&2; die "no summary.json"; }
"$python" - "$out/summary.json" <<'EOF' >&2
import json, sys
s = json.load(open(sys.argv[1]))
print(f"netns-testbed: {s['outcome']} at t = {s['t_end']:.1f} after {s['ticks']} ticks"
      f" ({s['wall_s']:.1f} s); peer age median {s['peer_age_ticks']['median']},"
      f" max {s['peer_age_ticks']['max']} ticks")
EOF
exit "$world_rc"
