#!/usr/bin/env bash
# Installs the TRMS stack as systemd services on a lab PC. Idempotent: run it again after
# `git pull` to update binaries and units; edited files in /etc/trms are never overwritten
# (the new version is put beside them as *.dist).
#
#   sudo deploy/install.sh                      # build, install, create user, daemon-reload
#   deploy/install.sh --prefix /tmp/root        # install into a directory instead of /
#   deploy/install.sh --dry-run                 # print what would be done, change nothing
#
# Options:
#   --prefix DIR   install under DIR as if it were / (a staging or test tree); the units and
#                  configs still name /usr/local/bin, /etc/trms, ... (their paths on the PC)
#   --dry-run      print each action instead of doing it
#   --no-build     do not run cargo; use the binaries already in --bin-dir
#   --bin-dir DIR  where the release binaries are (default: target/release of this checkout)
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/.." && pwd)
prefix=/
dry=0
build=1
bindir="$repo/target/release"
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=${2:?--prefix needs a directory}; shift 2 ;;
    --prefix=*) prefix=${1#--prefix=}; shift ;;
    --dry-run) dry=1; shift ;;
    --no-build) build=0; shift ;;
    --bin-dir) bindir=${2:?--bin-dir needs a directory}; build=0; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$prefix" in /*) ;; *) prefix="$(pwd)/$prefix" ;; esac
prefix=${prefix%/}
root=${prefix:-/}
bins="trms trms-plant trms-observer trms-controller trms-logger trms-bridge"
units="trms.target trms-plant.service trms-observer.service trms-controller.service trms-logger.service trms-bridge.service"

say() { printf '%s\n' "$*"; }
run() {
  if [ "$dry" = 1 ]; then say "would run: $*"; else "$@"; fi
}
# Installs SRC to DST with MODE unless DST already has the same content.
put() {
  local mode=$1 src=$2 dst=$3
  if [ -f "$dst" ] && cmp -s "$src" "$dst"; then return 0; fi
  run install -D -m "$mode" "$src" "$dst"
  [ "$dry" = 1 ] || say "installed $dst"
}
# Config files: a file the lab edited is kept; the new default goes beside it.
put_config() {
  local src=$1 dst=$2
  if [ -f "$dst" ] && ! cmp -s "$src" "$dst"; then
    put 0644 "$src" "$dst.dist"
    say "kept your $dst (the new default is $dst.dist)"
  else
    put 0644 "$src" "$dst"
  fi
}

if [ "$root" = / ] && [ "$dry" = 0 ] && [ "$(id -u)" != 0 ]; then
  echo "install.sh: installing into / needs root (sudo), or use --prefix DIR / --dry-run" >&2
  exit 1
fi

# 1. Binaries.
if [ "$build" = 1 ]; then
  command -v cargo >/dev/null || { echo "install.sh: cargo not found; build elsewhere and use --bin-dir" >&2; exit 1; }
  say "building release binaries (cargo build --release --workspace --bins) ..."
  run cargo build --release --workspace --bins --manifest-path "$repo/Cargo.toml"
fi
for b in $bins; do
  if [ "$dry" = 0 ] && [ ! -x "$bindir/$b" ]; then
    echo "install.sh: $bindir/$b missing (build first, or pass --bin-dir)" >&2; exit 1
  fi
done
for b in $bins; do
  if [ "$dry" = 1 ] && [ ! -x "$bindir/$b" ]; then say "would install $prefix/usr/local/bin/$b"; continue; fi
  put 0755 "$bindir/$b" "$prefix/usr/local/bin/$b"
done

# 2. Units, configuration, tmpfiles and sysusers entries, docs.
for u in $units; do put 0644 "$here/systemd/$u" "$prefix/etc/systemd/system/$u"; done
for c in stack.toml iceoryx2.toml trms.env; do put_config "$here/etc/trms/$c" "$prefix/etc/trms/$c"; done
put 0644 "$here/tmpfiles.d/trms.conf" "$prefix/usr/lib/tmpfiles.d/trms.conf"
put 0644 "$here/sysusers.d/trms.conf" "$prefix/usr/lib/sysusers.d/trms.conf"
put 0644 "$here/README.md" "$prefix/usr/local/share/doc/trms/deploy/README.md"

# 3. User and group, runtime and state directories.
if command -v systemd-sysusers >/dev/null; then
  if [ "$root" = / ]; then run systemd-sysusers trms.conf
  else run systemd-sysusers --root="$prefix" "$prefix/usr/lib/sysusers.d/trms.conf"; fi
elif [ "$root" = / ]; then
  getent group trms >/dev/null || run groupadd --system trms
  getent passwd trms >/dev/null || run useradd --system --gid trms --home-dir /var/lib/trms --shell /usr/sbin/nologin trms
else
  say "systemd-sysusers not found: user trms not created under $prefix"
fi
if command -v systemd-tmpfiles >/dev/null; then
  if [ "$root" = / ]; then run systemd-tmpfiles --create trms.conf
  else run systemd-tmpfiles --root="$prefix" --create "$prefix/usr/lib/tmpfiles.d/trms.conf"; fi
fi

# 4. Tell systemd (only on a running system, for /).
if [ "$root" = / ] && [ -d /run/systemd/system ]; then
  run systemctl daemon-reload
  say "done. Start:  sudo systemctl start trms.target    (at boot: sudo systemctl enable trms.target)"
  say "      Watch:  systemctl status 'trms-*'   journalctl -u 'trms-*' -f   ls /var/lib/trms/run"
else
  say "done (into $root; systemd not reloaded)."
fi
