#!/usr/bin/env bash
# Installs the package for real, `dpkg -i` as root, in a throwaway copy of this machine: a
# private mount namespace in which / is an overlay (the host's / read-only below, a tmpfs
# above) and the commands run chrooted into it. The host's files, users and dpkg database
# stay as they were. Checks what the maintainer scripts do (docs/deploy.md, "Running
# without root"): install makes the qualm system user and /var/lib/qualm owned by it, a
# reinstall changes neither and warns about a security directory others may read, purge
# keeps the user and a database. Exits 77 (with the reason) where it cannot run: not root,
# or no namespace or overlay.
#
#   dpkg_install.sh DEB
set -euo pipefail
deb=$(realpath "$1")
fail() { echo "FAIL: $*" >&2; exit 1; }
skip() { echo "skip: $*" >&2; exit 77; }
[ "$(id -u)" = 0 ] || skip "dpkg -i needs root"
unshare --mount --propagation private true 2>/dev/null || skip "cannot make a mount namespace"

host_user=$(getent passwd qualm || true)
ovl=$(mktemp -d /tmp/qualm-dpkg-install.XXXXXX)
trap 'rmdir "$ovl"' EXIT
# shellcheck disable=SC2016  # expanded inside the namespace
unshare --mount --propagation private bash -c '
  set -euo pipefail
  ovl=$1 deb=$2
  mount -t tmpfs qualm-dpkg-install "$ovl"
  mkdir "$ovl/upper" "$ovl/work" "$ovl/root"
  mount -t overlay overlay -o "lowerdir=/,upperdir=$ovl/upper,workdir=$ovl/work" "$ovl/root" ||
    exit 77
  for d in proc sys dev; do mount --rbind "/$d" "$ovl/root/$d"; done
  # The package, wherever it is (/tmp may be a mount the overlay does not show).
  mkdir "$ovl/root/qualm-deb"
  mount --bind "$(dirname "$deb")" "$ovl/root/qualm-deb"
  exec chroot "$ovl/root" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin \
    bash -s "/qualm-deb/$(basename "$deb")"' install "$ovl" "$deb" <<'CHECKS' || {
set -euo pipefail
deb=$1
fail() { echo "FAIL: $*" >&2; exit 1; }
# A qualm user of this machine's (a Qualm package installed on it) goes, in the overlay only.
if getent passwd qualm > /dev/null; then userdel qualm; fi
if getent group qualm > /dev/null; then groupdel qualm; fi

dpkg -i "$deb" > /tmp/dpkg-i.log 2>&1 || { cat /tmp/dpkg-i.log >&2; fail "dpkg -i failed"; }
echo "ok: dpkg -i $(basename "$deb") (in the overlay)"
IFS=: read -r _ _ uid gid _ home shell < <(getent passwd qualm) || fail "no qualm user after install"
[ "$(getent group qualm | cut -d: -f3)" = "$gid" ] || fail "the qualm user's group is not qualm"
[ "$uid" -lt 1000 ] || fail "qualm is not a system user (uid $uid)"
[ "$home" = /var/lib/qualm ] || fail "qualm's home is $home"
[ "$shell" = /usr/sbin/nologin ] || fail "qualm's shell is $shell"
echo "ok: system user qualm (uid $uid, group qualm), home $home, shell $shell"
[ "$(stat -c '%U:%G %a' /var/lib/qualm)" = "qualm:qualm 750" ] ||
  fail "/var/lib/qualm is $(stat -c '%U:%G %a' /var/lib/qualm), not qualm:qualm 750"
echo "ok: /var/lib/qualm is qualm:qualm 750"
for f in /etc/qualm/qualm.env /etc/qualm/robot-config.json; do
  [ "$(stat -c '%U %a' "$f")" = "root 644" ] || fail "$f is $(stat -c '%U %a' "$f")"
done

# A reinstall runs postinst again: the same user, no error. A security directory that the
# qualm group cannot read, or that others can, is reported.
mkdir -m 0755 /etc/qualm/security
install -m 0644 /dev/null /etc/qualm/security/key.pem
dpkg -i "$deb" > /tmp/dpkg-i2.log 2>&1 || { cat /tmp/dpkg-i2.log >&2; fail "reinstall failed"; }
[ "$(id -u qualm)" = "$uid" ] || fail "the reinstall changed qualm's uid"
grep -q "/etc/qualm/security must be owned root:qualm" /tmp/dpkg-i2.log ||
  { cat /tmp/dpkg-i2.log >&2; fail "no warning about a world-readable /etc/qualm/security"; }
echo "ok: reinstalled, the same qualm user; warned about a world-readable /etc/qualm/security"
chown -R root:qualm /etc/qualm/security
chmod -R u=rwX,g=rX,o= /etc/qualm/security
dpkg -i "$deb" > /tmp/dpkg-i3.log 2>&1 || { cat /tmp/dpkg-i3.log >&2; fail "reinstall failed"; }
if grep -q "/etc/qualm/security must be" /tmp/dpkg-i3.log; then
  cat /tmp/dpkg-i3.log >&2
  fail "warned about a root:qualm 0750 /etc/qualm/security"
fi
# The qualm user reads its keys; nobody else does.
setpriv --reuid=qualm --regid=qualm --init-groups cat /etc/qualm/security/key.pem ||
  fail "the qualm user cannot read /etc/qualm/security/key.pem"
! setpriv --reuid=nobody --regid=nogroup --clear-groups cat /etc/qualm/security/key.pem \
    2> /dev/null || fail "nobody can read /etc/qualm/security/key.pem"
echo "ok: root:qualm 0750 / 0640: the qualm user reads the keys, nobody does not"

# Purge: the user and a database stay; an empty /var/lib/qualm goes.
install -o qualm -g qualm -m 0640 /dev/null /var/lib/qualm/qualm.db
dpkg --purge qualm > /tmp/dpkg-purge.log 2>&1 || { cat /tmp/dpkg-purge.log >&2; fail "purge failed"; }
[ -f /var/lib/qualm/qualm.db ] || fail "purge removed the database"
getent passwd qualm > /dev/null || fail "purge removed the qualm user"
dpkg -i "$deb" > /tmp/dpkg-i4.log 2>&1 || { cat /tmp/dpkg-i4.log >&2; fail "install after purge failed"; }
[ "$(id -u qualm)" = "$uid" ] || fail "install after purge changed qualm's uid"
rm /var/lib/qualm/qualm.db
dpkg --purge qualm > /tmp/dpkg-purge2.log 2>&1 || { cat /tmp/dpkg-purge2.log >&2; fail "purge failed"; }
[ ! -e /var/lib/qualm ] || fail "purge left an empty /var/lib/qualm"
echo "ok: purge keeps the qualm user and a database, removes an empty /var/lib/qualm"
CHECKS
  code=$?
  [ "$code" = 77 ] && skip "cannot mount an overlay of /"
  exit "$code"
}
[ "$(getent passwd qualm || true)" = "$host_user" ] || fail "the host's users changed: the overlay leaked"
echo "ok: the host's users are unchanged"
