#!/usr/bin/env bash
# Installs what the deployment tests need and a fresh machine may lack: systemd-analyze
# (verify, security) and systemd-sysusers/systemd-tmpfiles, from Debian's `systemd` package.
# Called by tests/deploy.rs when systemd-analyze is missing; safe to run again.
set -euo pipefail
if command -v systemd-analyze >/dev/null && command -v systemd-sysusers >/dev/null; then
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "test-deps.sh: systemd-analyze missing; run: sudo apt-get install -y systemd" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends systemd >/dev/null
command -v systemd-analyze >/dev/null
