#!/usr/bin/env bash
# Installs what the tests need and a fresh machine may lack, from Debian's packages; safe to
# run again (it does nothing when everything is there). Usage: test-deps.sh [systemd|comedi|tmux]
#   systemd (default): systemd-analyze (verify, security) and systemd-sysusers/-tmpfiles, from
#                      the `systemd` package. Called by tests/deploy.rs when they are missing.
#   comedi:            comedilib (`libcomedi0`: libcomedi.so.0), which the plant's comedi
#                      backend loads at run time. Called by tests/rig.rs, which skips its
#                      real-library test (saying so) when this fails.
#   tmux:              the terminal the monitor's UI is driven in by tests/monitor.rs.
set -euo pipefail
what=${1:-systemd}
case "$what" in
  systemd)
    have() { command -v systemd-analyze >/dev/null && command -v systemd-sysusers >/dev/null; }
    pkg=systemd ;;
  comedi)
    have() { /sbin/ldconfig -p 2>/dev/null | grep -q 'libcomedi\.so\.0 '; }
    pkg=libcomedi0 ;;
  tmux)
    have() { command -v tmux >/dev/null; }
    pkg=tmux ;;
  *)
    echo "test-deps.sh: unknown dependency '$what' (systemd, comedi or tmux)" >&2
    exit 2 ;;
esac
if have; then
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "test-deps.sh: $pkg missing; run: sudo apt-get install -y $pkg" >&2
  exit 1
fi
if ! command -v apt-get >/dev/null; then
  echo "test-deps.sh: $pkg missing and no apt-get to install it" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "$pkg" >/dev/null
have || { echo "test-deps.sh: $pkg installed but still not found" >&2; exit 1; }
