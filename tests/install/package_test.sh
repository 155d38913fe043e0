#!/usr/bin/env bash
# ctest install.debian_package: makes the .deb with cpack (into a temporary directory),
# checks its name, control fields, maintainer scripts and contents, installs it for real
# with `dpkg -i` in a throwaway overlay of / (dpkg_install.sh: as root only; it says why
# when it cannot), unpacks it with `dpkg -x` into a staging root and runs <root>/usr from
# there with the source and build trees hidden.
# Skips (exit 77) when web/node_modules is missing: the package must carry the
# dashboard's chart library, and `(cd web && npm ci)` fetches it (scripts/test does).
#
#   package_test.sh CPACK SOURCE_DIR BUILD_DIR VERSION DOMAIN
set -euo pipefail
cpack=$1 src=$2 build=$3 version=$4 domain=$5
fail() { echo "FAIL: $*" >&2; exit 1; }
if [ ! -f "$src/web/node_modules/uplot/dist/uPlot.esm.js" ]; then
  echo "skip: $src/web/node_modules/uplot is missing; run (cd web && npm ci)" >&2
  exit 77
fi
tmp=$(mktemp -d /tmp/qualm-package-test.XXXXXX)
trap 'rm -rf "$tmp"' EXIT

"$cpack" --config "$build/CPackConfig.cmake" -B "$tmp/out" > "$tmp/cpack.log" 2>&1 ||
  { cat "$tmp/cpack.log" >&2; fail "cpack failed"; }
deb=$tmp/out/qualm_${version}_amd64.deb
[ -f "$deb" ] || { ls "$tmp/out" >&2; fail "no $(basename "$deb")"; }
echo "ok: $(basename "$deb"), $(stat -c %s "$deb") bytes"

dpkg-deb -I "$deb" > "$tmp/info.txt"
depends=$(sed -n 's/^ Depends: //p' "$tmp/info.txt")
[ -n "$depends" ] || fail "no Depends line (dpkg-shlibdeps did not run?)"
echo "ok: Depends: $depends"
# Every dependency is a Debian package name this machine knows (it built the binaries).
for p in $(echo "$depends" | sed 's/([^)]*)//g; s/,/ /g'); do
  dpkg-query -W "$p" > /dev/null 2>&1 || fail "Depends names '$p', which is not an installed package"
done
for p in libfastrtps2.9 libopencv-videoio406 libsqlite3-0; do
  grep -q "$p" <<< "$depends" || fail "Depends lacks $p"
done
grep -q "^ Version: $version$" "$tmp/info.txt" || fail "Version is not $version"
grep -q "^ Architecture: amd64$" "$tmp/info.txt" || fail "Architecture is not amd64"
dpkg-deb --ctrl-tarfile "$deb" | tar -xO ./conffiles > "$tmp/conffiles" ||
  fail "no conffiles in the control archive"
grep -qx /etc/qualm/robot-config.json "$tmp/conffiles" || fail "robot-config.json is not a conffile"
# postinst makes the qualm user the units run as, with adduser.
grep -q "adduser" <<< "$depends" || fail "Depends lacks adduser (postinst runs it)"
dpkg-deb --ctrl-tarfile "$deb" | tar -tvf - > "$tmp/control.txt"
for script in postinst postrm; do
  grep -q -- "^-rwxr-xr-x .* \./$script$" "$tmp/control.txt" ||
    { cat "$tmp/control.txt" >&2; fail "no executable $script in the control archive"; }
done

dpkg -c "$deb" | awk '{print $6}' > "$tmp/contents.txt"
echo "ok: dpkg -c lists $(wc -l < "$tmp/contents.txt") entries"
for f in ./usr/bin/qualm ./usr/bin/qualm-uncertainty ./usr/share/qualm/qos/qualm.xml \
         ./usr/share/qualm/models/flow-kp3.calibration.json \
         ./usr/share/qualm/web/node_modules/uplot/dist/uPlot.esm.js \
         ./usr/lib/systemd/system/qualm-policy@.service ./etc/qualm/qualm.env \
         ./etc/qualm/robot-config.json; do
  grep -qx "$f" "$tmp/contents.txt" || fail "the package lacks $f"
done
# Only /usr and /etc: nothing of the build machine's paths (a staging dir, /tmp, /work).
if grep -v -E '^\./$|^\./usr/|^\./etc/' "$tmp/contents.txt"; then fail "files outside /usr and /etc"; fi
# The units start the package's binaries, with the package's files.
grep -q "^ExecStart=/usr/bin/qualm-policy --model /usr/share/qualm/models/flow-kp3.qvla" \
  "$src/deploy/qualm-policy@.service" || fail "qualm-policy@.service does not run /usr/bin/qualm-policy"

# The maintainer scripts, run by dpkg: the qualm user and /var/lib/qualm.
code=0
bash "$src/tests/install/dpkg_install.sh" "$deb" || code=$?
[ "$code" = 0 ] || [ "$code" = 77 ] || fail "the package's install in an overlay failed"
[ "$code" = 0 ] || echo "note: the package was not installed for real (see above)" >&2

dpkg -x "$deb" "$tmp/root"
bash "$src/tests/install/run_isolated.sh" "$src" "$build" "$tmp/root/usr" "$version" "$domain" 1
