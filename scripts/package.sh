#!/usr/bin/env bash
# Builds the Debian package of matchingd (cargo-deb) and checks it:
#   1. lintian reports no errors;
#   2. its dependencies are met on this host (dpkg --dry-run);
#   3. it installs into a throwaway root (dpkg --root, maintainer scripts run chrootless with
#      DPKG_ROOT): the binary, the unit, the conffiles and the service user are there;
#   3b. the installed unit's sandboxing rates at most 2.0 (systemd-analyze security --offline);
#   4. the installed binary runs the daemon on the installed config (data-dir and instance moved
#      into the throwaway root): `matchingd status` answers, `matchingd stop` ends it;
#   5. remove keeps the conffiles, purge leaves nothing of the package.
# With --system (root and a running systemd) it then installs on this host, starts the service,
# checks `matchingd status`, stops it and purges the package.
#
# Usage: bash scripts/package.sh [--debug] [--system]
#   --debug   package the debug build (target/debug/matchingd, what the tests built) instead
#             of building a release: what CI checks
# Installs cargo-deb (cargo install) and lintian (apt-get) when they are missing. Prints the
# .deb's path last.
set -euo pipefail
cd "$(dirname "$0")/.."
fail() { echo "package.sh: $*" >&2; exit 1; }
. scripts/require-toolchain.sh
require_toolchain

profile=release
system=""
for arg in "$@"; do
  case "$arg" in
    --debug) profile=dev ;;
    --system) system=1 ;;
    -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
    *) echo "package.sh: unknown option $arg (see --help)" >&2; exit 2 ;;
  esac
done

CARGO_DEB_VERSION=3.8.0
if [ "$(cargo deb --version 2>/dev/null | awk '{print $2}')" != "$CARGO_DEB_VERSION" ]; then
  echo "installing cargo-deb $CARGO_DEB_VERSION (cargo install --locked cargo-deb)"
  cargo install --locked --quiet cargo-deb --version "$CARGO_DEB_VERSION"
fi
sudo=""
[ "$(id -u)" -ne 0 ] && sudo="sudo -n"
if ! command -v lintian >/dev/null 2>&1; then
  echo "installing lintian (apt-get install lintian)"
  # A fresh image may have no package lists yet: update them once when the install finds none.
  $sudo apt-get install -y -q lintian >/dev/null 2>&1 \
    || { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q lintian >/dev/null; } \
    || fail "could not install lintian (sudo apt-get install lintian)"
fi

out="$(mktemp -d)"
root="$(mktemp -d)"
daemon_pid=""
cleanup() {
  [ -n "$daemon_pid" ] && kill "$daemon_pid" 2>/dev/null || true
  rm -rf "$root" "$out"
}
trap cleanup EXIT

echo "== cargo deb ($profile)"
if [ "$profile" = dev ]; then
  cargo build -q -p matchingd --locked
  # cargo-deb warns that a dev profile is not meant for releases: this one is only checked.
  cargo deb -p matchingd --profile dev --no-build --strip --fast -o "$out/" 2>&1 \
    | grep -v -e 'dev profile is not supported' -e 'To enable debug symbols' || true
else
  # The release profile keeps line tables for profiling; the packaged binary is stripped
  # (lintian: unstripped-binary-or-object).
  cargo deb -p matchingd --locked --strip -o "$out/"
fi
deb="$(ls "$out"/matchingd_*.deb)"

echo "== lintian"
lintian --fail-on error "$deb" 2>&1 | grep -v 'running with root privileges' || true
lintian --fail-on error "$deb" >/dev/null 2>&1 || fail "lintian reports errors on $deb"

echo "== dependencies on this host (dpkg --dry-run)"
$sudo dpkg --dry-run -i "$deb" >/dev/null || fail "its dependencies are not met on this host"

echo "== install into a throwaway root"
mkdir -p "$root/var/lib/dpkg/info" "$root/var/lib/dpkg/updates" "$root/var/lib/dpkg/triggers"
touch "$root/var/lib/dpkg/status" "$root/var/lib/dpkg/available"
# Dependencies are the host's (checked above): the empty root has none installed.
dpkg_root() {
  $sudo dpkg --root="$root" --force-script-chrootless --force-depends --force-not-root \
    --log=/dev/null "$@"
}
dpkg_root -i "$deb" >"$out/dpkg.log" 2>&1 || { cat "$out/dpkg.log"; fail "dpkg -i failed"; }
for f in usr/bin/matchingd usr/lib/systemd/system/matchingd.service \
         usr/lib/sysusers.d/matchingd.conf etc/matchingd/matchingd.toml \
         etc/iceoryx2/iceoryx2.toml usr/share/doc/matchingd/copyright; do
  [ -e "$root/$f" ] || fail "not installed: /$f"
done
conffiles="$(dpkg-query --admindir="$root/var/lib/dpkg" -W -f='${Conffiles}' matchingd)"
grep -q '/etc/matchingd/matchingd.toml' <<<"$conffiles" || fail "the config is not a conffile"
grep -q '^matchingd:' "$root/etc/passwd" || fail "postinst made no matchingd user"
echo "installed: binary, unit, sysusers entry, conffiles, user $(grep '^matchingd:' "$root/etc/passwd")"

echo "== the unit's sandboxing (systemd-analyze security --offline)"
unit="$root/usr/lib/systemd/system/matchingd.service"
if command -v systemd-analyze >/dev/null 2>&1; then
  # The overall exposure on systemd's 0-10 scale, in tenths: at most 2.0.
  systemd-analyze security --offline=true "$unit" 2>&1 | tail -1
  systemd-analyze security --offline=true --threshold=20 "$unit" >/dev/null 2>&1 \
    || fail "the unit's exposure is above 2.0 (systemd-analyze security --offline=true $unit)"
else
  echo "(systemd-analyze is not installed: the unit's sandboxing was not rated)"
fi

echo "== the installed binary runs the daemon on the installed config"
config="$root/etc/matchingd/matchingd.toml"
instance="package-$$"
sed -i -e "s#^data-dir = .*#data-dir = \"$root/var/lib/matchingd\"#" \
  -e "s#^instance = .*#instance = \"$instance\"#" "$config"
"$root/usr/bin/matchingd" config --config "$config" >/dev/null
NO_COLOR=1 "$root/usr/bin/matchingd" -q run --config "$config" &
daemon_pid=$!
up=""
for _ in $(seq 60); do
  if "$root/usr/bin/matchingd" status --config "$config" >"$out/status.txt" 2>/dev/null; then
    up=1
    break
  fi
  kill -0 "$daemon_pid" 2>/dev/null || fail "the daemon ended before its roles answered"
  sleep 2
done
[ -n "$up" ] || fail "no role answered matchingd status within 120 s"
cat "$out/status.txt"
"$root/usr/bin/matchingd" stop --config "$config"
wait "$daemon_pid" || fail "the daemon did not end cleanly"
daemon_pid=""

echo "== remove, then purge"
dpkg_root -r matchingd >"$out/dpkg.log" 2>&1 || { cat "$out/dpkg.log"; fail "dpkg -r failed"; }
[ ! -e "$root/usr/bin/matchingd" ] || fail "remove left /usr/bin/matchingd"
[ -e "$root/etc/matchingd/matchingd.toml" ] || fail "remove did not keep the config"
dpkg_root -P matchingd >"$out/dpkg.log" 2>&1 || { cat "$out/dpkg.log"; fail "dpkg -P failed"; }
left="$(cd "$root" && find . -path ./var/lib/dpkg -prune -o -path ./etc -prune -o -type f -print)"
[ -z "$left" ] || fail "purge left files: $left"
for d in etc/matchingd etc/iceoryx2 var/lib/matchingd; do
  [ ! -e "$root/$d" ] || fail "purge left /$d"
done
echo "removed and purged cleanly"

if [ -n "$system" ]; then
  [ -d /run/systemd/system ] || fail "--system needs a running systemd"
  echo "== on this host: install, start the service, status, purge"
  $sudo dpkg -i "$deb" >/dev/null
  $sudo systemctl start matchingd
  sleep 5
  $sudo su -s /bin/sh matchingd -c 'matchingd status' || fail "the service's roles do not answer"
  $sudo systemctl stop matchingd
  $sudo dpkg -P matchingd >/dev/null
else
  echo "(systemctl start was not tried: pass --system on a host with systemd running)"
fi

# The package, kept where cargo-deb puts it by default.
mkdir -p target/debian
cp "$deb" target/debian/
echo "target/debian/$(basename "$deb")"
