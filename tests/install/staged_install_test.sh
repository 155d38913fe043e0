#!/usr/bin/env bash
# ctest install.staged_prefix: `cmake --install` into a temporary prefix, moves the
# prefix elsewhere (an installed tree must not depend on where it was installed), checks
# its layout, and runs it with the source and build trees hidden (run_isolated.sh).
#
#   staged_install_test.sh CMAKE SOURCE_DIR BUILD_DIR VERSION DOMAIN
set -euo pipefail
cmake=$1 src=$2 build=$3 version=$4 domain=$5
tmp=$(mktemp -d /tmp/qualm-install-test.XXXXXX)
trap 'rm -rf "$tmp"' EXIT
fail() { echo "FAIL: $*" >&2; exit 1; }

"$cmake" --install "$build" --prefix "$tmp/staged" > "$tmp/install.log" 2>&1 ||
  { cat "$tmp/install.log" >&2; fail "cmake --install failed"; }
mv "$tmp/staged" "$tmp/moved"
prefix=$tmp/moved
echo "ok: installed $(find "$prefix" -type f | wc -l) files, moved to $prefix"

for f in bin/qualm bin/qualm-policy bin/qualm-uncertainty bin/qualm-robot bin/qualm-storage \
         bin/qualm-dashboard bin/qualm-camera-bridge \
         share/qualm/qos/qualm.xml share/qualm/web/index.html share/qualm/web/js/charts.js \
         share/qualm/scenes/catalog.json share/qualm/scenes/suite_goal.json \
         share/qualm/models/flow-kp3.qvla share/qualm/models/flow-kp3.calibration.json \
         share/qualm/models/flow-kp3.md \
         share/qualm/deploy/qualm.env share/qualm/deploy/robot-config.json \
         etc/qualm/qualm.env etc/qualm/robot-config.json \
         lib/systemd/system/qualm-policy@.service lib/systemd/system/qualm-uncertainty@.service \
         lib/systemd/system/qualm-storage.service lib/systemd/system/qualm-dashboard.service; do
  [ -f "$prefix/$f" ] || fail "$f is not installed"
done
# Every shipped model and scene file, and nothing of the npm package's own metadata.
[ "$(ls "$prefix/share/qualm/models" | wc -l)" = "$(ls "$src"/models/*.{qvla,md} "$src"/models/*.calibration.json | wc -l)" ] ||
  fail "share/qualm/models differs from models/"
[ ! -e "$prefix/share/qualm/web/package.json" ] || fail "web/package.json was installed"
echo "ok: layout"

charts=0
[ -f "$prefix/share/qualm/web/node_modules/uplot/dist/uPlot.esm.js" ] && charts=1
[ "$charts" = 1 ] || echo "note: web/node_modules is missing, so the charts are not installed" >&2
bash "$src/tests/install/run_isolated.sh" "$src" "$build" "$prefix" "$version" "$domain" "$charts"
