#!/usr/bin/env bash
# Installs what the system tests need and a fresh machine may lack, from Debian's packages:
# systemd-analyze (verify, security) and systemd-sysusers/systemd-tmpfiles (`systemd`), and
# tmux (the monitor's terminal UI is driven in it). Called by tests/deploy.rs and
# tests/monitor.rs when a tool is missing; safe to run again.
set -euo pipefail
need=()
command -v systemd-analyze >/dev/null && command -v systemd-sysusers >/dev/null || need+=(systemd)
command -v tmux >/dev/null || need+=(tmux)
if [ ${#need[@]} = 0 ]; then
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "test-deps.sh: ${need[*]} missing; run: sudo apt-get install -y ${need[*]}" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
command -v systemd-analyze >/dev/null && command -v tmux >/dev/null
