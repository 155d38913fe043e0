#!/usr/bin/env bash
# Runs an installed Qualm from its prefix alone, as a user would after `cmake --install`
# or `dpkg -i`: from /, with no Qualm variables set (the caller hides the source tree).
#
#   prefix_smoke.sh PREFIX VERSION DOMAIN REQUIRE_CHARTS(0|1)
#
# Checks: every binary's --version; qualm-uncertainty --help; that the default paths
# (model, QoS file, scenes, web root) resolve inside PREFIX/share/qualm; a short
# `qualm feed` scored and alerted by a qualm-uncertainty started from PREFIX on DOMAIN;
# the dashboard serving its pages (and, REQUIRE_CHARTS=1, the npm chart library).
set -euo pipefail
prefix=$1 version=$2 domain=$3 require_charts=$4
bin=$prefix/bin share=$prefix/share/qualm
work=$(mktemp -d /tmp/qualm-smoke.XXXXXX)
pids=()
cleanup() {
  for p in "${pids[@]+"${pids[@]}"}"; do kill -INT "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT
fail() { echo "FAIL: $*" >&2; exit 1; }

cd /
unset QUALM_SOURCE_DIR QUALM_DATA_DIR QUALM_QOS_FILE QUALM_DISCOVERY_SERVER ROS_DISCOVERY_SERVER
export QUALM_DOMAIN=$domain

for p in qualm qualm-policy qualm-uncertainty qualm-robot qualm-storage qualm-dashboard \
         qualm-camera-bridge; do
  got=$("$bin/$p" --version) || fail "$p --version exited $?"
  [ "$got" = "$p $version" ] || fail "$p --version printed '$got', not '$p $version'"
done
echo "ok: --version of 7 binaries: $("$bin/qualm" --version)"

"$bin/qualm-uncertainty" --help > "$work/help.txt" || fail "qualm-uncertainty --help exited $?"
grep -q -- "--calibration" "$work/help.txt" || fail "qualm-uncertainty --help lacks --calibration"
echo "ok: qualm-uncertainty --help"

# The defaults are the prefix's files, not the source tree's.
expect_help() {  # program, text
  "$bin/$1" --help | grep -qF -- "$2" || fail "$1 --help does not show '$2'"
}
expect_help qualm-policy "--model TEXT=$share/models/flow-kp3.qvla"
expect_help qualm-policy "$share/qos/qualm.xml"
expect_help qualm-robot "$share/scenes"
expect_help qualm-dashboard "$share/web"
echo "ok: default model, QoS file, scenes and web root are under $share"

"$bin/qualm-uncertainty" --threshold-perturbation 0.002 --log-level warn \
  > "$work/uncertainty.log" 2>&1 &
pids+=($!)
if ! "$bin/qualm" feed --robots 1 --episodes 2 --queries 20 --rate 100 --quiet \
     > "$work/feed.out" 2> "$work/feed.err"; then
  cat "$work/feed.out" "$work/feed.err" "$work/uncertainty.log" >&2
  fail "qualm feed against the prefix's qualm-uncertainty failed"
fi
grep -q "40 policy outputs sent, 40 scored" "$work/feed.err" ||
  { cat "$work/feed.err" >&2; fail "not every output was scored"; }
grep -q ">>> ALERT robot-1" "$work/feed.out" ||
  { cat "$work/feed.out" >&2; fail "the drifting episode raised no alert"; }
echo "ok: qualm feed: $(tail -1 "$work/feed.err")"

"$bin/qualm-dashboard" --no-dds --port 0 --db "$work/none.db" > "$work/dashboard.log" 2>&1 &
pids+=($!)
port=""
for _ in $(seq 100); do
  port=$(grep -o 'http://127.0.0.1:[0-9]*' "$work/dashboard.log" | head -1 | sed 's/.*://') || true
  [ -n "$port" ] && break
  sleep 0.05
done
[ -n "$port" ] || { cat "$work/dashboard.log" >&2; fail "the dashboard did not start"; }
curl -fsS "http://127.0.0.1:$port/index.html" | grep -q "<html" || fail "no index.html from $share/web"
if [ "$require_charts" = 1 ]; then
  curl -fsS -o /dev/null "http://127.0.0.1:$port/node_modules/uplot/dist/uPlot.esm.js" ||
    fail "the chart library is not served from $share/web/node_modules"
  echo "ok: the dashboard serves the pages and the chart library from $share/web"
else
  echo "ok: the dashboard serves the pages from $share/web"
fi
