#!/usr/bin/env bash
# Removes what deploy/install.sh installed. Idempotent. Keeps /etc/trms (your configuration),
# /var/lib/trms (your logs) and the trms user unless --purge is given.
#
#   sudo deploy/uninstall.sh [--purge]
#   deploy/uninstall.sh --prefix /tmp/root [--purge]
#   deploy/uninstall.sh --dry-run
set -euo pipefail
prefix=/
dry=0
purge=0
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=${2:?--prefix needs a directory}; shift 2 ;;
    --prefix=*) prefix=${1#--prefix=}; shift ;;
    --dry-run) dry=1; shift ;;
    --purge) purge=1; shift ;;
    -h|--help) sed -n '2,8p' "$0"; exit 0 ;;
    *) echo "uninstall.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$prefix" in /*) ;; *) prefix="$(pwd)/$prefix" ;; esac
prefix=${prefix%/}
root=${prefix:-/}
say() { printf '%s\n' "$*"; }
run() { if [ "$dry" = 1 ]; then say "would run: $*"; else "$@"; fi; }
# In a dry run `run` already printed the action: nothing was removed, so nothing is reported.
rm_file() { if [ -e "$1" ] || [ -L "$1" ]; then run rm -f "$1"; [ "$dry" = 1 ] || say "removed $1"; fi; }

if [ "$root" = / ] && [ "$dry" = 0 ] && [ "$(id -u)" != 0 ]; then
  echo "uninstall.sh: removing from / needs root (sudo), or use --prefix DIR / --dry-run" >&2
  exit 1
fi
units="trms.target trms-plant.service trms-observer.service trms-controller.service trms-logger.service trms-bridge.service"
if [ "$root" = / ] && [ -d /run/systemd/system ]; then
  run systemctl disable --now $units 2>/dev/null || true
fi
for u in $units; do rm_file "$prefix/etc/systemd/system/$u"; done
for b in trms trms-plant trms-observer trms-controller trms-logger trms-bridge; do rm_file "$prefix/usr/local/bin/$b"; done
rm_file "$prefix/usr/lib/tmpfiles.d/trms.conf"
rm_file "$prefix/usr/lib/sysusers.d/trms.conf"
rm_file "$prefix/usr/local/share/doc/trms/deploy/README.md"
[ -d "$prefix/usr/local/share/doc/trms/deploy" ] && run rmdir --ignore-fail-on-non-empty "$prefix/usr/local/share/doc/trms/deploy" "$prefix/usr/local/share/doc/trms"
if [ "$purge" = 1 ]; then
  for d in "$prefix/etc/trms" "$prefix/var/lib/trms" "$prefix/run/trms"; do
    if [ -e "$d" ]; then run rm -rf "$d"; [ "$dry" = 1 ] || say "removed $d"; fi
  done
  # Shared memory the stack may have left after a crash (its prefix from stack.toml).
  if [ "$root" = / ]; then
    for f in /dev/shm/trms_*; do [ -e "$f" ] && run rm -f "$f"; done
    if getent passwd trms >/dev/null; then run userdel trms; fi
    if getent group trms >/dev/null; then run groupdel trms 2>/dev/null || true; fi
  fi
else
  say "kept $prefix/etc/trms and $prefix/var/lib/trms (use --purge to remove them and the trms user)"
fi
if [ "$root" = / ] && [ -d /run/systemd/system ]; then run systemctl daemon-reload; fi
say "done."
