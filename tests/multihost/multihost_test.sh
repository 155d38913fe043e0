#!/usr/bin/env bash
# Qualm on three hosts without multicast: three Linux network namespaces joined by veth
# links, each with its own /dev/shm (so no shared memory crosses "hosts"):
#
#   base   10.96.0.1  br0   fast-discovery-server, qualm-storage, qualm-dashboard, curl (SSE)
#   robot1 10.96.0.2  eth0 ─ vb1 (port of br0)   qualm-policy, qualm-uncertainty, qualm-robot
#   robot2 10.96.0.3  eth0 ─ vb2 (port of br0)   qualm-policy, qualm-uncertainty, qualm-robot
#
# Every participant is a client of the base's discovery server. Checks:
#   1. before the server runs nothing is discovered (no robot is ready, nothing stored);
#   2. every policy query of both robots is a `steps` row in the base's database, every
#      episode with the robot's outcome and length;
#   3. the alerts in the database reached the dashboard's SSE stream (at least one);
#      every alert in the database is on it;
#   4. robot 2's link (vb2) cut for 5 s mid-episode: nothing of robot 2 reaches the base
#      while it is down, robot 2 goes on, its episodes complete (none aborted), and after
#      the restore the base has every step; chunks and observations it never got are
#      counted per episode (missing_chunks, missing_observations) and in ingest_counters;
#   5. no datagram reached the domain's multicast group and ports on any host
#      (multicast_listener.py, which hears a probe from robot 1 first).
# Prints the counts, and robot 2's longest pause between queries while cut off (Fast DDS's
# blocking UDP sends stall it; docs/deploy.md). Needs root, iproute2, util-linux (nsenter,
# unshare), curl, sqlite3, python3 and fastdds-tools; exits 77 (ctest SKIP) saying why
# when it cannot build the hosts. Logs and the database stay in a temp dir on failure.
#
# usage: multihost_test.sh SOURCE_DIR ROBOT POLICY UNCERTAINTY STORAGE DASHBOARD [DOMAIN]
set -uo pipefail

SKIP=77
if [ $# -lt 6 ]; then
  echo "usage: $0 SOURCE_DIR ROBOT POLICY UNCERTAINTY STORAGE DASHBOARD [DOMAIN]" >&2
  exit 2
fi
SRC=$1 ROBOT_BIN=$2 POLICY_BIN=$3 UNCERTAINTY_BIN=$4 STORAGE_BIN=$5 DASHBOARD_BIN=$6
DOMAIN=${7:-96}
PORT=11811           # the discovery server's (each namespace has its own ports)
HTTP=8080            # the dashboard's, inside the base namespace
SUBNET=10.96.0
SERVER=$SUBNET.1:$PORT
CUT_SECONDS=5
EPISODES_1=4         # robot 1
EPISODES_2=6         # robot 2: the cut falls in its second episode or a later one
SUITE=spatial-obj    # shifted: flow-kp3 fails it almost always, so episodes alert
OPEN_LOOP=4          # qualm-robot's default: one query per 4 control steps

started=$(date +%s%N)
skip() { echo "SKIP: $*" >&2; exit $SKIP; }
fail() { echo "FAIL: $*" >&2; exit 1; }
elapsed_ds() { echo $((($(date +%s%N) - started) / 100000000)); }  # tenths of a second
note() { local t; t=$(elapsed_ds); printf '[%4d.%d s] %s\n' $((t / 10)) $((t % 10)) "$*"; }

[ "$(id -u)" -eq 0 ] || skip "needs root to create network namespaces (run ctest as root)"
for tool in ip nsenter unshare curl sqlite3; do
  command -v $tool >/dev/null || skip "'$tool' is not installed (scripts/deps installs it)"
done
DISCOVERY_BIN=$(command -v fast-discovery-server) ||
  skip "no fast-discovery-server on PATH: install Debian's fastdds-tools (scripts/deps does)"
for b in "$ROBOT_BIN" "$POLICY_BIN" "$UNCERTAINTY_BIN" "$STORAGE_BIN" "$DASHBOARD_BIN"; do
  [ -x "$b" ] || { echo "FAIL: $b is not built" >&2; exit 1; }
done

TAG=qmh$$                                   # unique per run: namespaces qmh<pid>-<host>
HOSTS=(base robot1 robot2)
DIR=$(mktemp -d "${TMPDIR:-/tmp}/qualm-multihost.XXXXXX")
DB=$DIR/base.db
declare -A ANCHOR PID
WATCHDOG=
created=()

# Namespaces left by a run that was killed before its trap ran (its pid is gone).
for ns in $(ip netns list 2>/dev/null | grep -o '^qmh[0-9]*-[a-z0-9]*'); do
  owner=${ns#qmh}; owner=${owner%%-*}
  if ! kill -0 "$owner" 2>/dev/null; then
    ip netns pids "$ns" 2>/dev/null | xargs -r kill -KILL 2>/dev/null
    ip netns del "$ns" 2>/dev/null && echo "removed stale namespace $ns"
  fi
done

stop() {  # stop NAME...: SIGTERM, up to 10 s, then SIGKILL
  local name deadline
  for name in "$@"; do [ -n "${PID[$name]:-}" ] && kill -TERM "${PID[$name]}" 2>/dev/null; done
  deadline=$(($(date +%s) + 10))
  for name in "$@"; do
    [ -n "${PID[$name]:-}" ] || continue
    while kill -0 "${PID[$name]}" 2>/dev/null && [ "$(date +%s)" -lt $deadline ]; do sleep 0.1; done
    if kill -0 "${PID[$name]}" 2>/dev/null; then
      echo "$name did not stop on SIGTERM within 10 s: SIGKILL" >&2
      kill -KILL "${PID[$name]}" 2>/dev/null
    fi
    wait "${PID[$name]}" 2>/dev/null
    unset "PID[$name]"
  done
}

cleanup() {
  local rc=$?
  trap - EXIT INT TERM
  kill "$WATCHDOG" 2>/dev/null
  stop robot-1 robot-2 2>/dev/null
  stop policy-1 uncertainty-1 policy-2 uncertainty-2 2>/dev/null
  stop storage dashboard sse discovery mcast-base mcast-robot1 mcast-robot2 2>/dev/null
  for h in "${!ANCHOR[@]}"; do kill -KILL "${ANCHOR[$h]}" 2>/dev/null; wait "${ANCHOR[$h]}" 2>/dev/null; done
  for ns in "${created[@]}"; do
    ip netns pids "$ns" 2>/dev/null | xargs -r kill -KILL 2>/dev/null
    ip netns del "$ns" 2>/dev/null
  done
  if [ $rc -ne 0 ] && [ $rc -ne $SKIP ]; then
    for f in "$DIR"/*.log; do
      [ -f "$f" ] || continue
      echo "--- $(basename "$f") (last 25 lines)"
      tail -n 25 "$f"
    done
    echo "logs and database kept in $DIR"
  else
    rm -rf "$DIR"
  fi
  exit $rc
}
trap cleanup EXIT
trap 'echo "FAIL: interrupted or over the ${BUDGET} s budget" >&2; exit 130' INT TERM
# A budget below ctest's TIMEOUT, so the trap (not ctest's SIGKILL) ends a stuck run.
BUDGET=${MULTIHOST_BUDGET:-200}
(
  trap 'kill "$sleeper" 2>/dev/null; exit 0' TERM
  sleep "$BUDGET" &
  sleeper=$!
  wait "$sleeper" && kill -TERM $$
) >/dev/null 2>&1 &
WATCHDOG=$!

# --- the hosts -----------------------------------------------------------------------
net() { "$@" 2>"$DIR/ip.err" || skip "cannot build the network namespaces ($*: $(cat "$DIR/ip.err"))"; }
for h in "${HOSTS[@]}"; do
  net ip netns add "$TAG-$h"
  created+=("$TAG-$h")
  net ip -n "$TAG-$h" link set lo up
  # No IPv6 (its neighbour discovery is multicast too): the multicast check counts only DDS.
  ip netns exec "$TAG-$h" sysctl -q -w net.ipv6.conf.all.disable_ipv6=1 \
    net.ipv6.conf.default.disable_ipv6=1 >/dev/null 2>&1
done
net ip -n "$TAG-base" link add br0 type bridge
net ip -n "$TAG-base" addr add $SUBNET.1/24 dev br0
net ip -n "$TAG-base" link set br0 up
for r in 1 2; do
  net ip link add vb$r netns "$TAG-base" type veth peer name eth0 netns "$TAG-robot$r"
  net ip -n "$TAG-base" link set vb$r master br0
  net ip -n "$TAG-base" link set vb$r up
  net ip -n "$TAG-robot$r" addr add $SUBNET.$((r + 1))/24 dev eth0
  net ip -n "$TAG-robot$r" link set eth0 up
done
# One long-lived process per host holds its network namespace and a mount namespace with a
# private /dev/shm; every program of the host enters both (nsenter), so processes on one
# host share memory as on a real machine and no segment is visible across hosts.
for h in "${HOSTS[@]}"; do
  ip netns exec "$TAG-$h" unshare --mount --propagation private -- \
    sh -c 'mount -t tmpfs -o size=512m,mode=1777 qualm-shm /dev/shm && exec sleep 100000' \
    >"$DIR/anchor-$h.log" 2>&1 &
  ANCHOR[$h]=$!
done
sleep 0.3
for h in "${HOSTS[@]}"; do
  kill -0 "${ANCHOR[$h]}" 2>/dev/null ||
    skip "cannot give host $h its own /dev/shm: $(cat "$DIR/anchor-$h.log")"
done
for r in 1 2; do  # the link works both ways (bash's /dev/tcp: a refused connection answers)
  out=$(nsenter -t "${ANCHOR[robot$r]}" -n -- timeout 3 bash -c "exec 3<>/dev/tcp/$SUBNET.1/9" 2>&1)
  echo "$out" | grep -q 'Connection refused' || skip "robot$r cannot reach the base over veth: $out"
done
# 5. A listener per host on the domain's multicast group and ports; a probe datagram from
# robot 1 shows the listeners hear multicast across the bridge.
PYTHON=$(command -v python3) || skip "python3 is not installed"
declare -A MCAST_PROBE
address() { case $1 in base) echo $SUBNET.1 ;; robot1) echo $SUBNET.2 ;; robot2) echo $SUBNET.3 ;; esac; }
for h in "${HOSTS[@]}"; do
  nsenter -t "${ANCHOR[$h]}" -n -- "$PYTHON" "$(dirname "$0")/multicast_listener.py" "$DOMAIN" \
    "$DIR/mcast-$h.txt" "$(address $h)" 127.0.0.1 >"$DIR/mcast-$h.log" 2>&1 &
  PID[mcast-$h]=$!
done
listening() { for h in "${HOSTS[@]}"; do grep -q listening "$DIR/mcast-$h.log" || return 1; done; }
for _ in $(seq 50); do listening && break; sleep 0.1; done
nsenter -t "${ANCHOR[robot1]}" -n -- "$PYTHON" -c "
import socket; s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton('$SUBNET.2'))
s.sendto(b'qualm-probe', ('239.255.0.1', $((7400 + 250 * DOMAIN))))" ||
  skip "cannot send a multicast probe from robot1"
heard() { for h in "${HOSTS[@]}"; do grep -q "^$SUBNET.2:.* 11\$" "$DIR/mcast-$h.txt" 2>/dev/null || return 1; done; }
for _ in $(seq 50); do heard && break; sleep 0.1; done
heard || skip "the multicast listeners did not all hear robot1's probe: $(cat "$DIR"/mcast-*.log)"
for h in "${HOSTS[@]}"; do MCAST_PROBE[$h]=$(wc -l <"$DIR/mcast-$h.txt"); done

note "hosts up: $TAG-{base,robot1,robot2} on $SUBNET.0/24 (bridge br0 in base), logs in $DIR"

# --- the programs ---------------------------------------------------------------------
export QUALM_SOURCE_DIR=$SRC
unset QUALM_DOMAIN QUALM_DISCOVERY_SERVER QUALM_DB QUALM_QOS_FILE ROS_DISCOVERY_SERVER \
  FASTRTPS_DEFAULT_PROFILES_FILE FASTDDS_DEFAULT_PROFILES_FILE
DDS=(--domain "$DOMAIN" --discovery-server "$SERVER")

run_on() {  # run_on HOST NAME PROGRAM ARGS...
  local host=$1 name=$2
  shift 2
  nsenter --target "${ANCHOR[$host]}" --mount --net --wd="$SRC" -- "$@" >"$DIR/$name.log" 2>&1 &
  PID[$name]=$!
}
sql() { sqlite3 -readonly "$DB" "$1" 2>/dev/null; }
num() { local v; v=$(sql "$1"); echo "${v:-0}"; }
wait_for() {  # wait_for SECONDS WHAT COMMAND...: poll every 0.2 s
  local deadline=$(($(date +%s) + $1)) what=$2
  shift 2
  until "$@"; do
    [ "$(date +%s)" -lt $deadline ] || fail "timed out after the $what"
    sleep 0.2
  done
}
in_log() { grep -q -- "$2" "$DIR/$1.log" 2>/dev/null; }
alive() { kill -0 "${PID[$1]}" 2>/dev/null || fail "$1 exited early: $(tail -n 5 "$DIR/$1.log")"; }

run_on base storage "$STORAGE_BIN" "${DDS[@]}" --db "$DB"
run_on base dashboard "$DASHBOARD_BIN" "${DDS[@]}" --db "$DB" --host 127.0.0.1 --port $HTTP
for r in 1 2; do
  id=robot-$r
  run_on robot$r policy-$r "$POLICY_BIN" "${DDS[@]}" --model "$SRC/models/flow-kp3.qvla" \
    --robots $id --service-id policy/$id
  run_on robot$r uncertainty-$r "$UNCERTAINTY_BIN" "${DDS[@]}" --robots $id \
    --service-id uncertainty/$id --calibration "$SRC/models/flow-kp3.calibration.json" \
    --model-id flow-kp3 --alpha 0.1
done
run_on robot1 robot-1 "$ROBOT_BIN" "${DDS[@]}" --robot-id robot-1 --suites $SUITE \
  --episodes $EPISODES_1 --first-seed 3000000 --model-id flow-kp3 --wait-services 120 \
  --answer-timeout-ms 20000
run_on robot2 robot-2 "$ROBOT_BIN" "${DDS[@]}" --robot-id robot-2 --suites $SUITE \
  --episodes $EPISODES_2 --first-seed 3001000 --model-id flow-kp3 --wait-services 120 \
  --answer-timeout-ms 20000

dashboard_up() { nsenter -t "${ANCHOR[base]}" -n -- curl -sf -o /dev/null "http://127.0.0.1:$HTTP/api/status"; }
wait_for 60 "dashboard's start" dashboard_up
run_on base sse curl -sN "http://127.0.0.1:$HTTP/api/events?topics=episode,alert"
services_up() {
  in_log storage 'recording domain' && in_log policy-1 'on domain' &&
    in_log policy-2 'on domain' && in_log uncertainty-1 'serving on domain' &&
    in_log uncertainty-2 'serving on domain' && in_log robot-1 'waiting for' &&
    in_log robot-2 'waiting for'
}
wait_for 60 "services' start" services_up
note "every program runs; no discovery server yet"

# 1. Without the server nobody finds anybody, not even the processes of one host.
sleep 4
for n in storage dashboard policy-1 uncertainty-1 robot-1 policy-2 uncertainty-2 robot-2; do alive $n; done
for r in 1 2; do
  ! in_log robot-$r ' is up' && ! in_log robot-$r 'ready after' ||
    fail "robot-$r discovered services before the discovery server ran"
done
[ "$(num 'SELECT count(*) FROM episodes')" -eq 0 ] || fail "episodes stored before the discovery server ran"
grep -q '^event: episode' "$DIR/sse.log" && fail "episode events on SSE before the discovery server ran"
note "4 s without a server: no robot ready, nothing stored, nothing on SSE"

run_on base discovery "$DISCOVERY_BIN" -i 0 -l $SUBNET.1 -p $PORT
wait_for 90 "robots' readiness" bash -c "grep -q 'ready after' '$DIR/robot-1.log' && grep -q 'ready after' '$DIR/robot-2.log'"
note "discovery server $SERVER up; both robots ready"

# 4. Cut robot 2's link mid-episode: once its first episode ended and the second has steps.
mid_episode() {
  [ "$(num "SELECT count(*) FROM episodes WHERE robot_id = 'robot-2' AND outcome != 'running'")" -ge 1 ] &&
    [ "$(num "SELECT count(*) FROM episodes WHERE robot_id = 'robot-2' AND outcome = 'running' AND queries BETWEEN 4 AND 30")" -ge 1 ]
}
wait_for 120 "robot 2's second episode" mid_episode
CUT_EPISODE=$(sql "SELECT episode_id FROM episodes WHERE robot_id = 'robot-2' AND outcome = 'running' ORDER BY started_ns DESC LIMIT 1")
steps2() { num "SELECT count(*) FROM steps s JOIN episodes e USING (episode_id) WHERE e.robot_id = 'robot-$1'"; }
ip -n "$TAG-base" link set vb2 down
cut_ns=$(date +%s%N)
note "robot 2's link down during $CUT_EPISODE ($(steps2 2) steps of robot 2 stored)"
sleep 1
r2_before=$(steps2 2) r1_before=$(steps2 1)
sleep $((CUT_SECONDS - 1))
r2_after=$(steps2 2) r1_after=$(steps2 1)
# Steps robot 2 scored after the cut (250 ms for what was in flight) that reached the base:
# none may have, whatever storage's backlog.
leaked=$(num "SELECT count(*) FROM steps s JOIN episodes e USING (episode_id) WHERE e.robot_id = 'robot-2' AND s.stamp_ns > $cut_ns + 250000000")
ip -n "$TAG-base" link set vb2 up
restore_ns=$(date +%s%N)
note "robot 2's link up again after ${CUT_SECONDS} s; stored during the last $((CUT_SECONDS - 1)) s of the cut: robot 2 $((r2_after - r2_before)) steps, robot 1 $((r1_after - r1_before))"
[ "$leaked" -eq 0 ] ||
  fail "$leaked steps robot 2 made after its link went down reached the base before the restore: the cut cut nothing"
alive robot-2

# The robots run their schedules to the end.
for r in 1 2; do
  deadline=$(($(date +%s) + 150))
  while kill -0 "${PID[robot-$r]}" 2>/dev/null; do
    [ "$(date +%s)" -lt $deadline ] || fail "robot-$r did not finish its episodes"
    sleep 0.2
  done
  wait "${PID[robot-$r]}"
  code=$?
  unset "PID[robot-$r]"
  [ $code -eq 0 ] || fail "robot-$r exited $code"
done
note "both robots finished their schedules"

# The robots' own account: "robot robot-N: <episode> <suite> task T seed S: <outcome> after L steps"
episodes_of() { sed -n "s/.*robot robot-$1: \(robot-$1-[0-9-]*\) [^ ]* task [0-9]* seed [0-9]*: \([a-z]*\) after \([0-9]*\) steps.*/\1 \2 \3/p" "$DIR/robot-$1.log"; }
for r in 1 2; do
  [ "$(episodes_of $r | wc -l)" -eq "$([ $r -eq 1 ] && echo $EPISODES_1 || echo $EPISODES_2)" ] ||
    fail "robot-$r's log does not list its episodes"
done
# Storage has everything once the last end events and steps are in.
all_stored() {
  local r id outcome length
  for r in 1 2; do
    while read -r id outcome length; do
      [ "$(num "SELECT count(*) FROM episodes WHERE episode_id = '$id' AND outcome = '$outcome' AND length = $length AND queries = $(((length + OPEN_LOOP - 1) / OPEN_LOOP))")" -eq 1 ] || return 1
    done < <(episodes_of $r)
  done
}
deadline=$(($(date +%s) + 30))
until all_stored; do
  [ "$(date +%s)" -lt $deadline ] || break
  sleep 0.5
done
sleep 1  # the SSE stream and the last batch
stop policy-1 uncertainty-1 policy-2 uncertainty-2
stop storage
stop dashboard sse discovery
note "services stopped"

# --- 2. every step in the base's database ------------------------------------------------
echo
printf '%-22s %-8s %6s %8s %7s %6s %7s %5s %8s %8s %6s\n' episode outcome length queries \
  stored missq chunks obs m_chunk m_obs alert
total_missing_chunks=0 total_missing_obs=0
for r in 1 2; do
  executed=0 stored=0 chunks=0 obs=0 mc=0 mo=0
  while read -r id outcome length; do
    queries=$(((length + OPEN_LOOP - 1) / OPEN_LOOP))
    row=$(sql "SELECT outcome, length, queries, missing_queries, missing_chunks, missing_observations, alerted,
                 (SELECT count(*) FROM steps WHERE episode_id = '$id'),
                 (SELECT count(*) FROM chunks WHERE episode_id = '$id'),
                 (SELECT count(*) FROM observations WHERE episode_id = '$id'),
                 (SELECT count(*) FROM steps WHERE episode_id = '$id' AND step % $OPEN_LOOP = 0 AND step < $length)
               FROM episodes WHERE episode_id = '$id'")
    [ -n "$row" ] || fail "episode $id of robot-$r is not in the base's database"
    IFS='|' read -r db_outcome db_length db_queries missq m_chunks m_obs alerted n_steps n_chunks n_obs n_valid <<<"$row"
    printf '%-22s %-8s %6s %8s %7s %6s %7s %5s %8s %8s %6s\n' "$id" "$db_outcome" "$db_length" \
      "$queries" "$n_steps" "$missq" "$n_chunks" "$n_obs" "$m_chunks" "$m_obs" "$alerted"
    [ "$db_outcome" = "$outcome" ] || fail "$id: the robot says $outcome, the database $db_outcome"
    [ "$db_length" -eq "$length" ] || fail "$id: the robot ran $length steps, the database says $db_length"
    [ "$n_steps" -eq "$queries" ] && [ "$n_valid" -eq "$queries" ] && [ "$missq" -eq 0 ] ||
      fail "$id: $queries queries executed, $n_steps steps stored ($n_valid at the robot's query steps, $missq missing)"
    # What did not arrive is counted: stored + missing = executed, per stream.
    [ $((n_chunks + m_chunks)) -eq "$queries" ] || fail "$id: $n_chunks chunks + $m_chunks missing != $queries queries"
    [ $((n_obs + m_obs)) -eq "$queries" ] || fail "$id: $n_obs observations + $m_obs missing != $queries queries"
    [ "$outcome" != aborted ] || fail "$id of robot-$r was aborted"
    executed=$((executed + queries)) stored=$((stored + n_steps)) chunks=$((chunks + n_chunks))
    obs=$((obs + n_obs)) mc=$((mc + m_chunks)) mo=$((mo + m_obs))
  done < <(episodes_of $r)
  eval "R${r}_SUMMARY='robot-$r: $(episodes_of $r | wc -l) episodes, $executed queries executed, $stored steps stored, $chunks chunks ($mc missing), $obs observations ($mo missing)'"
  total_missing_chunks=$((total_missing_chunks + mc)) total_missing_obs=$((total_missing_obs + mo))
done
[ "$(num "SELECT value FROM ingest_counters WHERE name = 'missing_chunks'")" -eq $total_missing_chunks ] &&
  [ "$(num "SELECT value FROM ingest_counters WHERE name = 'missing_observations'")" -eq $total_missing_obs ] ||
  fail "ingest_counters disagree with the episodes' missing counts ($total_missing_chunks, $total_missing_obs)"
[ "$(num "SELECT count(*) FROM episodes")" -eq $((EPISODES_1 + EPISODES_2)) ] || fail "episodes the robots did not run are stored"

# 4. robot 2 kept working while cut off; the cut episode completed.
cut_outcome=$(sql "SELECT outcome FROM episodes WHERE episode_id = '$CUT_EPISODE'")
during=$(num "SELECT count(*) FROM steps s JOIN episodes e USING (episode_id) WHERE e.robot_id = 'robot-2' AND s.stamp_ns BETWEEN $cut_ns AND $restore_ns")
[ "$cut_outcome" = success ] || [ "$cut_outcome" = failure ] || fail "the cut episode $CUT_EPISODE ended '$cut_outcome'"
[ "$during" -gt 0 ] || fail "robot 2 made no query while its link was down"
# The longest pause between two queries of robot 2 in the cut episode, and elsewhere.
gap_cut=$(sql "SELECT max(d) FROM (SELECT (stamp_ns - lag(stamp_ns) OVER (ORDER BY step)) / 1000000 AS d FROM steps WHERE episode_id = '$CUT_EPISODE')")
gap_other=$(sql "SELECT max(d) FROM (SELECT (stamp_ns - lag(stamp_ns) OVER (PARTITION BY episode_id ORDER BY step)) / 1000000 AS d FROM steps WHERE episode_id != '$CUT_EPISODE')")
cut_lost=$(sql "SELECT missing_chunks || ' chunks, ' || missing_observations || ' observations' FROM episodes WHERE episode_id = '$CUT_EPISODE'")

# 3. alerts: the database's and the dashboard's SSE stream's.
db_alerts=$(sql "SELECT episode_id || ' ' || method FROM alerts ORDER BY 1")
sse_alerts=$(grep -A1 '^event: alert' "$DIR/sse.log" | grep '^data:' |
  sed -n 's/.*"episode_id":"\([^"]*\)".*/\1/p;' | paste -d' ' - <(grep -A1 '^event: alert' "$DIR/sse.log" |
  grep '^data:' | sed -n 's/.*"method":"\([^"]*\)".*/\1/p') | sort -u)
n_db_alerts=$(printf '%s' "$db_alerts" | grep -c .)
n_sse_alerts=$(printf '%s' "$sse_alerts" | grep -c .)
n_sse_episodes=$(grep -c '^event: episode' "$DIR/sse.log")
[ "$n_sse_alerts" -ge 1 ] || fail "no alert on the dashboard's SSE stream"
[ "$db_alerts" = "$sse_alerts" ] ||
  fail "alerts differ: database [$db_alerts], SSE [$sse_alerts]"
alerts_2=$(printf '%s\n' "$sse_alerts" | grep -c '^robot-2' || true)

# 5. no multicast: nothing reached the DDS multicast ports on any host but the probe.
for h in "${HOSTS[@]}"; do
  extra=$(($(wc -l <"$DIR/mcast-$h.txt") - MCAST_PROBE[$h]))
  [ $extra -eq 0 ] || fail "multicast DDS traffic on host $h: $(tail -n +$((MCAST_PROBE[$h] + 1)) "$DIR/mcast-$h.txt" | head -5)"
done

wall=$(($(elapsed_ds) / 10))
echo
echo "== multihost: 3 hosts (network namespaces), discovery server $SERVER, 0 datagrams on the DDS multicast group and ports (a probe was heard)"
echo "   $R1_SUMMARY"
echo "   $R2_SUMMARY"
echo "   alerts: $n_db_alerts in the database, $n_sse_alerts on the dashboard's SSE stream ($alerts_2 of robot-2), $n_sse_episodes episode events"
echo "   link cut: robot 2 off for ${CUT_SECONDS} s during $CUT_EPISODE ($cut_outcome); $during of its queries made while cut off, all stored after the restore; that episode lost $cut_lost"
echo "   robot 2's longest pause between two queries: ${gap_cut} ms in the cut episode, ${gap_other} ms in every other episode of both robots"
echo "   wall time $wall s"
echo "PASS"
