#!/usr/bin/env bash
# Runs `prefix_smoke.sh ARGS...` with the source and build trees hidden: in a private
# mount namespace (unshare, as root) each is covered by an empty tmpfs, so a path into
# either fails as it would on a machine that never had them. Where no namespace can be
# made (not root), it runs from / with the Qualm variables unset, and says so.
#
#   run_isolated.sh SOURCE_DIR BUILD_DIR SMOKE_ARGS...
set -euo pipefail
src=$1 build=$2
shift 2
here=$(cd "$(dirname "$0")" && pwd)
# The script itself lives in the source tree: run a copy.
copy=$(mktemp /tmp/qualm-prefix-smoke.XXXXXX.sh)
trap 'rm -f "$copy"' EXIT
cp "$here/prefix_smoke.sh" "$copy"
if unshare --mount --propagation private true 2>/dev/null; then
  unshare --mount --propagation private bash -c '
    set -e
    mount -t tmpfs qualm-hidden "$1"
    case "$2" in "$1"/*) ;; *) mount -t tmpfs qualm-hidden "$2" ;; esac
    [ -z "$(ls -A "$1")" ] || { echo "FAIL: $1 is still visible" >&2; exit 1; }
    echo "ok: $1 and $2 hidden (private mount namespace)"
    shift 2
    exec bash "$@"' hide "$src" "$build" "$copy" "$@"
else
  echo "note: cannot make a mount namespace (not root?); the source tree stays visible" >&2
  bash "$copy" "$@"
fi
