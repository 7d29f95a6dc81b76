#!/usr/bin/env bash
# The deployment under a live systemd: boots systemd in a throwaway container
# (systemd-nspawn), installs the stack with deploy/install.sh as a lab would, and checks
# start-up, the running loop, restarts after SIGKILL, the watchdog, SCHED_FIFO as user trms,
# a clean stop and the uninstall. One summary line per check; exit 1 if any check fails.
#
#   sudo deploy/test-in-container.sh                 # the checks (25-40 s on a cached root)
#   sudo deploy/test-in-container.sh --e2e 60        # then a 60 s stack run under systemd
#                                                    # beside 60 s `trms run`s on the host
# Options:
#   --bin-dir DIR    the five release binaries (default: target/release of this checkout;
#                    build them first: cargo build --release --workspace --bins)
#   --cache DIR      where the container's root is kept between runs (default
#                    /var/tmp/trms-nspawn; the root is DIR/root-<codename>, built with
#                    debootstrap from Debian's packages on first use: 108 s measured)
#   --rebuild-root   build the root again even if a cached one exists
#   --e2e SECONDS    after the checks, one stabilize run of SECONDS under systemd, then
#                    `trms run`s of the same length on the host with the same stack.toml
#                    (unpinned, and with the loop threads on CPU 1): end-to-end latency
#   --rounds N       repeat those runs N times, alternating (default 1)
#   --out DIR        evidence: journal, `systemctl show`, summaries (default
#                    CACHE/runs/<UTC time>; the newest 10 runs are kept, CACHE/last-run
#                    links to the newest)
#
# Needs root, systemd-nspawn (Debian: systemd-container), debootstrap and jq; installs the
# missing ones with apt-get. Leaves nothing on the host: the container's mounts live in its
# own mount namespace, its root is booted with --volatile=overlay (every change goes to a
# tmpfs that disappears with it), it has its own /dev/shm, IPC and network namespaces, and a
# trap powers it off (then kills it) whatever happens; the last check looks at the host.
# Where the units' LimitRTPRIO cannot take effect (no CAP_SYS_RESOURCE to hand on, as on the
# team's VM) it says why (SKIP rt-limit) and goes on with deploy/systemd/rt-capability.conf.
set -uo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/.." && pwd)
bindir="$repo/target/release"
cache=/var/tmp/trms-nspawn
rebuild=0
e2e=0
rounds=1
out=
while [ $# -gt 0 ]; do
  case "$1" in
    --bin-dir) bindir=${2:?--bin-dir needs a directory}; shift 2 ;;
    --cache) cache=${2:?--cache needs a directory}; shift 2 ;;
    --rebuild-root) rebuild=1; shift ;;
    --e2e) e2e=${2:?--e2e needs seconds}; shift 2 ;;
    --rounds) rounds=${2:?--rounds needs a count}; shift 2 ;;
    --out) out=${2:?--out needs a directory}; shift 2 ;;
    -h|--help) sed -n '2,26p' "$0"; exit 0 ;;
    *) echo "test-in-container.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done
case "$e2e$rounds" in *[!0-9]*) echo "test-in-container.sh: --e2e and --rounds take whole numbers" >&2; exit 2 ;; esac
[ "$(id -u)" = 0 ] || { echo "test-in-container.sh: needs root (systemd-nspawn)" >&2; exit 1; }
bindir=$(cd "$bindir" 2>/dev/null && pwd) || { echo "test-in-container.sh: no directory $bindir" >&2; exit 1; }
for b in trms trms-plant trms-observer trms-controller trms-logger trms-bridge; do
  [ -x "$bindir/$b" ] || { echo "test-in-container.sh: $bindir/$b missing (cargo build --release --workspace --bins)" >&2; exit 1; }
done
suite=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
[ -n "$suite" ] || { echo "test-in-container.sh: no VERSION_CODENAME in /etc/os-release (a Debian host is needed)" >&2; exit 1; }
root="$cache/root-$suite"
if [ -z "$out" ]; then
  out="$cache/runs/$(date -u +%Y%m%dT%H%M%SZ)-$$"
  mkdir -p "$cache/runs"
  ls -1d "$cache"/runs/*/ 2>/dev/null | sort | head -n -9 | xargs -r rm -rf
  [ -L "$cache/last-run" ] || rm -rf "$cache/last-run"
  ln -sfn "$out" "$cache/last-run"
fi
machine="trms-test-$$"
nspawn_pid=
leader=
t_script=$(date +%s)

# ---------------------------------------------------------------------------------------
# Reporting

npass=0
nfail=0
nskip=0
failed=()
# check NAME STATUS DETAIL: the one summary line of a check.
check() {
  if [ "$2" = 0 ]; then
    printf 'PASS  %-16s %s\n' "$1" "$3"; npass=$((npass + 1))
  else
    printf 'FAIL  %-16s %s\n' "$1" "$3"; nfail=$((nfail + 1)); failed+=("$1")
  fi
  printf '%s %s %s\n' "$([ "$2" = 0 ] && echo PASS || echo FAIL)" "$1" "$3" >>"$out/checks.log"
}
# skip NAME REASON: a check this machine cannot run, with the measured reason (not a pass).
skip() {
  printf 'SKIP  %-16s %s\n' "$1" "$2"; nskip=$((nskip + 1))
  printf 'SKIP %s %s\n' "$1" "$2" >>"$out/checks.log"
}
note() { printf '%s\n' "$*" >>"$out/checks.log"; }
die() { echo "test-in-container.sh: $*" >&2; exit 1; }

# ---------------------------------------------------------------------------------------
# Host dependencies and the cached root

ensure_host_tools() {
  local need=()
  command -v systemd-nspawn >/dev/null || need+=(systemd-container)
  command -v debootstrap >/dev/null || need+=(debootstrap)
  command -v jq >/dev/null || need+=(jq)
  [ ${#need[@]} = 0 ] && return 0
  echo "installing ${need[*]} (apt-get) ..."
  export DEBIAN_FRONTEND=noninteractive
  timeout 600 apt-get update -qq && timeout 600 apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null \
    || die "cannot install ${need[*]}"
}

# Unmounts whatever debootstrap may have left mounted under DIR (it mounts /proc and /sys
# inside the tree while it configures packages).
unmount_under() {
  local m
  for m in $(findmnt -rn -o TARGET | grep -F "$1" | sort -r); do umount -l "$m" 2>/dev/null; done
}

# The root is built once into a temporary directory and renamed when complete, so an
# interrupted build is never mistaken for a cached root. Timers and services that would only
# add noise to a 1-2 minute boot (apt, fstrim, e2scrub, getty) are masked.
build_root() {
  local tmp="$root.building"
  unmount_under "$tmp"
  rm -rf "$tmp" "$root"
  mkdir -p "$cache"
  local t
  t=$(date +%s)
  echo "building the container root $root with debootstrap ($suite, minbase + systemd) ..."
  # The mirror is debootstrap's default unless TRMS_DEBOOTSTRAP_MIRROR names another.
  if ! timeout 1800 debootstrap --variant=minbase --include=systemd,systemd-sysv,dbus,procps \
       "$suite" "$tmp" ${TRMS_DEBOOTSTRAP_MIRROR:-} >"$cache/debootstrap.log" 2>&1; then
    unmount_under "$tmp"; rm -rf "$tmp"
    die "debootstrap failed (see $cache/debootstrap.log)"
  fi
  unmount_under "$tmp"
  systemctl --root="$tmp" mask --quiet apt-daily.timer apt-daily-upgrade.timer dpkg-db-backup.timer \
    e2scrub_all.timer e2scrub_reap.service fstrim.timer getty@tty1.service systemd-pstore.service 2>/dev/null
  echo "built by deploy/test-in-container.sh on $(date -u +%FT%TZ) in $(( $(date +%s) - t )) s" >"$tmp/.trms-test-root"
  mv "$tmp" "$root"
  echo "root built in $(( $(date +%s) - t )) s"
}

# ---------------------------------------------------------------------------------------
# The container

# ct [-t SECONDS] CMD...: runs CMD inside the container (all its namespaces), bounded.
ct() {
  local t=30
  if [ "$1" = -t ]; then t=$2; shift 2; fi
  timeout --kill-after=5 "$t" nsenter --target "$leader" --all --root --wd \
    env -i PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8 SYSTEMD_PAGER= \
    SYSTEMD_COLORS=0 "$@"
}

# wait_for SECONDS CMD...: polls CMD every 0.2 s until it succeeds; 1 on timeout.
wait_for() {
  local until=$(( $(date +%s) + $1 )); shift
  while ! "$@" >/dev/null 2>&1; do
    [ "$(date +%s)" -ge "$until" ] && return 1
    sleep 0.2
  done
}

# host_has_cap BIT: the capability is in this shell's bounding set (what nspawn can pass on).
host_has_cap() {
  local bnd
  bnd=$(awk '/^CapBnd:/ {print $2}' /proc/self/status)
  [ $(( (16#$bnd >> $1) & 1 )) = 1 ]
}

nspawn_dir_existed=1
boot() {
  [ -d /run/systemd/nspawn ] || nspawn_dir_existed=0
  # CAP_SYS_RESOURCE (PID 1 raising the units' LimitRTPRIO/LimitMEMLOCK) is in nspawn's
  # default set only if this host has it; CAP_IPC_LOCK is added for the rt-capability.conf
  # drop-in that stands in for the limits where they cannot be raised (see check_rt_limit).
  local caps=CAP_IPC_LOCK
  host_has_cap 24 && caps+=,CAP_SYS_RESOURCE
  systemd-nspawn --quiet --directory="$root" --volatile=overlay --private-network \
    --register=no --keep-unit --machine="$machine" --capability="$caps" \
    --bind-ro="$repo/deploy:/src/deploy" --bind-ro="$bindir:/src/bin" \
    --boot </dev/null >"$out/console.log" 2>&1 &
  nspawn_pid=$!
  # The container's PID 1 is the child of nspawn in another PID namespace (nspawn's
  # short-lived intermediate child is in ours: entering that one leads nowhere).
  local until=$(( $(date +%s) + 30 )) c mine
  mine=$(readlink /proc/self/ns/pid)
  while [ -z "$leader" ]; do
    for c in $(ps -o pid= --ppid "$nspawn_pid" 2>/dev/null); do
      [ "$(readlink "/proc/$c/ns/pid" 2>/dev/null)" != "$mine" ] && [ -n "$(readlink "/proc/$c/ns/pid" 2>/dev/null)" ] && leader=$c
    done
    kill -0 "$nspawn_pid" 2>/dev/null || return 1
    [ "$(date +%s)" -ge "$until" ] && return 1
    [ -n "$leader" ] || sleep 0.1
  done
  # Right after the fork the manager may not answer yet ("initializing" at once, or no
  # socket): ask again until it reports the end of the boot.
  wait_for 90 booted
}
booted() {
  local state
  state=$(ct -t 30 systemctl is-system-running --wait 2>/dev/null)
  [ "$state" = running ] || [ "$state" = degraded ]
}

# Powers the container off (bounded), kills it if it does not go, and removes the state
# directory nspawn created on this host.
shutdown_container() {
  [ -n "$nspawn_pid" ] || return 0
  if kill -0 "$nspawn_pid" 2>/dev/null; then
    [ -n "$leader" ] && ct -t 10 systemctl poweroff >/dev/null 2>&1
    for _ in $(seq 1 150); do kill -0 "$nspawn_pid" 2>/dev/null || break; sleep 0.2; done
    if kill -0 "$nspawn_pid" 2>/dev/null; then
      echo "container did not power off within 30 s: killing it" >&2
      kill -KILL "$nspawn_pid" 2>/dev/null
    fi
  fi
  wait "$nspawn_pid" 2>/dev/null
  nspawn_pid=
  # nspawn removes its propagation directory itself, except when it had to be killed.
  rmdir "/run/systemd/nspawn/propagate/$machine" 2>/dev/null
  if [ "$nspawn_dir_existed" = 0 ]; then
    rmdir /run/systemd/nspawn/propagate /run/systemd/nspawn/locks /run/systemd/nspawn 2>/dev/null
  fi
}

shm_before=
mnt_before=
on_exit() {
  local rc=$?
  trap - EXIT INT TERM
  if [ -n "$leader" ] && [ -n "$nspawn_pid" ] && kill -0 "$nspawn_pid" 2>/dev/null; then
    ct -t 20 journalctl -b -o json --no-pager >"$out/journal.json" 2>/dev/null
    ct -t 20 journalctl -b --no-pager -o short-precise >"$out/journal.txt" 2>/dev/null
  fi
  shutdown_container
  unmount_under "$root.building"
  if [ -n "$mnt_before" ]; then
    # Other people's work on this machine may add /dev/shm files or mounts meanwhile: what
    # counts is what this test could have left, i.e. anything naming the container, its root
    # or nspawn, the deployment's iceoryx2 prefix (the container has its own /dev/shm, so it
    # must never appear here) and the prefixes of the host `trms run`s of --e2e.
    local left=() shm_new mnt_now procs ours other
    shm_new=$(comm -13 <(echo "$shm_before") <(ls -A /dev/shm | sort))
    ours="^(trms_$(for f in "$out"/e2e-host*/stack.toml; do [ -f "$f" ] && sed -n 's/^iceoryx_prefix = "\(.*\)"/|\1/p' "$f"; done | tr -d '\n'))"
    other=$(printf '%s' "$shm_new" | grep -v -E "$ours" | grep -c . )
    shm_new=$(printf '%s' "$shm_new" | grep -E "$ours" | tr '\n' ' ')
    [ -z "${shm_new// /}" ] || left+=("shared memory: $shm_new")
    mnt_now=$(findmnt -rn -o TARGET,SOURCE | grep -F -e "$root" -e "$cache" -e nspawn -e "$machine")
    [ -z "$mnt_now" ] || left+=("mounts: $(echo "$mnt_now" | tr '\n' ' ')")
    procs=$(for p in /proc/[0-9]*; do [ "$(readlink "$p/root" 2>/dev/null)" = "$root" ] && echo "${p#/proc/}"; done | tr '\n' ' ')
    [ -z "$procs" ] || left+=("processes rooted in the container: $procs")
    [ -z "$nspawn_pid" ] || left+=("nspawn $nspawn_pid still running")
    [ ! -e "/run/systemd/nspawn/propagate/$machine" ] || left+=("/run/systemd/nspawn/propagate/$machine")
    if [ ${#left[@]} = 0 ]; then
      check host-clean 0 "container gone; no mount, process or /dev/shm file of this test left on the host (new /dev/shm files of other users meanwhile: $other)"
    else
      check host-clean 1 "${left[*]}"
    fi
    echo "$npass passed, $nfail failed, $nskip skipped ($(( $(date +%s) - t_script )) s; evidence in $out)"
    [ "$nfail" = 0 ] || rc=1
  fi
  exit "$rc"
}

# ---------------------------------------------------------------------------------------
# Reading the running stack

units="trms-plant trms-observer trms-controller trms-logger"
# prop UNIT PROPERTY: one `systemctl show` value.
prop() { ct systemctl show -p "$2" --value "$1.service"; }
# show UNIT TAG: the evidence, `systemctl show` of the unit at a moment of the test.
show() {
  ct systemctl show "$1.service" -p Id,Type,ActiveState,SubState,Result,MainPID,ExecMainPID,ExecMainCode,ExecMainStatus,NRestarts,StatusText,WatchdogUSec,LimitRTPRIO,LimitMEMLOCK,User,ActiveEnterTimestamp,ActiveEnterTimestampMonotonic,ExecMainStartTimestampMonotonic \
    >"$out/show-$1-$2.txt" 2>&1
}
# The plant's next tick, from its checkpoint (rewritten every 20 ms by the running plant;
# the logger's health.csv is buffered, so it lags by seconds). 0 if there is none yet.
plant_tick() {
  local k
  k=$(ct cat /var/lib/trms/run/plant.checkpoint.json 2>/dev/null | jq -r '.next_k // 0' 2>/dev/null)
  echo "${k:-0}"
}
# Bytes of the logger's trajectory (all segments): rows need a measurement, an estimate
# and a command, so growth means the whole loop runs.
traj_bytes() { ct sh -c 'cat /var/lib/trms/run/trajectory*.csv 2>/dev/null | wc -c'; }
ticks_advance() { # ticks_advance FROM: the plant's tick moved past FROM
  [ "$(plant_tick)" -gt "$1" ]
}
plant_inactive() { [ "$(prop trms-plant ActiveState)" = inactive ]; }
all_inactive() {
  local u
  for u in $units; do [ "$(prop "$u" ActiveState)" = inactive ] || return 1; done
}
active_running() { [ "$(prop "$1" ActiveState)/$(prop "$1" SubState)" = active/running ]; }
restarted() { # restarted UNIT NRESTARTS_BEFORE PID_BEFORE
  local n pid
  n=$(prop "$1" NRestarts); pid=$(prop "$1" MainPID)
  [ "${n:-0}" -gt "$2" ] && [ "$pid" != "$3" ] && [ "$pid" != 0 ] && active_running "$1"
}
now_us() { date +%s%6N; }

# ---------------------------------------------------------------------------------------
# The journal, after the run: times are CLOCK_REALTIME microseconds (the container shares
# the host's clocks).

journal=
# jev AFTER_US UNIT REGEX: the time of the first entry of UNIT after AFTER_US whose message
# matches REGEX (UNIT is systemd's own messages about it, or the service's output).
jev() {
  jq -r --argjson after "$1" --arg unit "$2.service" --arg re "$3" -s '
    [ .[] | select((.__REALTIME_TIMESTAMP | tonumber) > $after
                   and ((.UNIT // ._SYSTEMD_UNIT // "") == $unit)
                   and ((.MESSAGE | type) == "string") and (.MESSAGE | test($re))) ]
    | first | .__REALTIME_TIMESTAMP // empty' "$journal"
}
ms() { # ms FROM_US TO_US: milliseconds, or "?" when either is missing
  if [ -n "$1" ] && [ -n "$2" ]; then awk -v a="$1" -v b="$2" 'BEGIN { printf "%.0f", (b - a) / 1000 }'; else echo "?"; fi
}
# The offset realtime - monotonic (us), from the journal's own entries.
mono_offset() {
  jq -r -s 'map((.__REALTIME_TIMESTAMP | tonumber) - (.__MONOTONIC_TIMESTAMP | tonumber)) | .[length / 2 | floor]' "$journal"
}

# ---------------------------------------------------------------------------------------
# The checks

check_boot() {
  local t ok=0
  t=$(date +%s%N)
  boot || ok=1
  local failed_units=
  [ "$ok" = 0 ] && failed_units=$(ct systemctl --failed --plain --no-legend | awk '{print $1}' | tr '\n' ' ')
  check boot "$ok" "systemd $(ct systemctl --version 2>/dev/null | awk 'NR==1 {print $2}') in $machine ($(ms "${t%???}" "$(now_us)") ms to '$(ct systemctl is-system-running 2>/dev/null)')${failed_units:+; failed units: $failed_units}"
  [ "$ok" = 0 ]
}

check_install() {
  local ok=0 dry
  # First as a new user would: the dry run, which must change nothing and claim nothing.
  dry=$(ct /src/deploy/install.sh --dry-run --bin-dir /src/bin 2>&1)
  echo "$dry" >"$out/install-dry-run.txt"
  if echo "$dry" | grep -q '^installed '; then ok=1; note "dry run printed 'installed'"; fi
  ct test -e /etc/trms && { ok=1; note "dry run created /etc/trms"; }
  ct /src/deploy/install.sh --bin-dir /src/bin >"$out/install.txt" 2>&1 || { ok=1; note "install.sh failed"; }
  # Enabled as the README says for a lab PC (start at boot); this also keeps the stopped
  # units loaded, so `systemctl show` still has their exit status after the stop.
  ct systemctl enable --quiet trms.target || { ok=1; note "systemctl enable trms.target failed"; }
  local n
  n=$(ct systemctl list-unit-files --no-legend 'trms*' | wc -l)
  [ "$n" = 6 ] || { ok=1; note "unit files: $n"; }
  # The zenoh bridge is installed but left to the lab to enable: the stack never needs it.
  [ "$(ct systemctl is-enabled trms-bridge.service 2>/dev/null)" = disabled ] || { ok=1; note "trms-bridge enabled by install.sh"; }
  ct getent passwd trms >/dev/null || { ok=1; note "no user trms"; }
  ct test -d /var/lib/trms/run || { ok=1; note "no /var/lib/trms/run"; }
  check install "$ok" "install.sh --bin-dir: 6 units (trms.target enabled, trms-bridge installed but disabled), user trms ($(ct id -u trms 2>/dev/null)), /etc/trms, /var/lib/trms/run; --dry-run changed and claimed nothing"
}

t_start=
t0_ns=
period_ns=
check_start() {
  local ok=0 u bad=""
  t_start=$(now_us)
  ct -t 60 systemctl start trms.target || { ok=1; bad+=" systemctl start failed;"; }
  for u in $units; do
    wait_for 10 active_running "$u" || { ok=1; bad+=" ${u#trms-} $(prop "$u" ActiveState)/$(prop "$u" SubState);"; }
    show "$u" start
    [ "$(prop "$u" Type)" = notify ] || { ok=1; bad+=" ${u#trms-} not Type=notify;"; }
    [ -n "$(prop "$u" StatusText)" ] || { ok=1; bad+=" ${u#trms-} no STATUS=;"; }
  done
  # Order: every stage was started after the plant was READY (Type=notify, After=).
  local ready_plant order=ok
  ready_plant=$(prop trms-plant ActiveEnterTimestampMonotonic)
  for u in trms-observer trms-controller trms-logger; do
    [ "$(prop "$u" ExecMainStartTimestampMonotonic)" -ge "$ready_plant" ] || { order="$u started before the plant was ready"; ok=1; }
  done
  ct systemctl --no-pager status 'trms-*' >"$out/status-start.txt" 2>&1
  check start "$ok" "trms.target: all four active (running) after READY (Type=notify, STATUS= set), plant READY before the others started: $order${bad:+; failed:$bad}"
}

# The run's schedule (tick 0 on the monotonic clock, the period), from the checkpoint.
read_schedule() {
  local ck
  ck=$(ct cat /var/lib/trms/run/plant.checkpoint.json 2>/dev/null)
  t0_ns=$(echo "$ck" | jq -r '.t0_ns // empty' 2>/dev/null)
  period_ns=$(echo "$ck" | jq -r '.period_ns // empty' 2>/dev/null)
  [ -n "$t0_ns" ]
}

check_loop() {
  local ok=0 a b ta tb
  wait_for 20 ticks_advance 0 || ok=1
  a=$(plant_tick); ta=$(traj_bytes); sleep 2; b=$(plant_tick); tb=$(traj_bytes)
  [ "$b" -gt "$a" ] || ok=1
  [ "$tb" -gt "$ta" ] || ok=1
  local files
  files=$(ct ls /var/lib/trms/run 2>/dev/null | tr '\n' ' ')
  read_schedule || { ok=1; note "no checkpoint"; }
  check loop "$ok" "plant tick $a -> $b in 2 s (checkpoint), trajectory $ta -> $tb bytes (logger); run dir: $files"
}

# RT_STATUS UNIT: "policy priority uid" of the loop thread (the one SCHED_FIFO thread), or the
# policies of all threads when none is SCHED_FIFO.
loop_thread_rt() {
  local pid=$1 tid line fifo=()
  for tid in $(ct ls "/proc/$pid/task" 2>/dev/null); do
    line=$(ct chrt -p "$tid" 2>/dev/null | tr '\n' ' ')
    case "$line" in *SCHED_FIFO*) fifo+=("$tid:$(ct cat "/proc/$pid/task/$tid/comm"):$(echo "$line" | sed -n 's/.*priority: \([0-9]*\).*/\1/p')") ;; esac
  done
  echo "${fifo[*]}"
}

# The priority the deployment asks for (stack.toml).
want_prio() { ct sed -n 's/^rt_priority *= *\([0-9]*\).*/\1/p' /etc/trms/stack.toml; }

# Restarts the stack from scratch (a clean stop removes the checkpoint) and waits until the
# loop runs again.
restart_stack() {
  ct -t 60 systemctl stop trms.target
  wait_for 30 all_inactive || return 1
  ct sh -c 'rm -rf /var/lib/trms/run/*'
  t_start=$(now_us)
  ct -t 60 systemctl start trms.target || return 1
  local u
  for u in $units; do wait_for 10 active_running "$u" || return 1; done
  wait_for 20 ticks_advance 0 && read_schedule
}

# Does the units' LimitRTPRIO reach the plant? If not, why, measured: the process's own
# limits, the unit's setting, the capability systemd needs to raise a hard limit, and the
# cgroup the loop thread is in. When the cause is this machine (no CAP_SYS_RESOURCE to hand
# on), the units get the rt-capability.conf drop-in instead and the stack restarts, so the
# SCHED_FIFO check below still runs as user trms.
rt_via=
check_rt_limit() {
  local want pid lim fifo
  want=$(want_prio)
  pid=$(prop trms-plant MainPID)
  if [ "${pid:-0}" = 0 ]; then
    rt_via="nothing (the plant is not running)"
    check rt-limit 1 "the plant is not running ($(prop trms-plant ActiveState)/$(prop trms-plant SubState))"
    return
  fi
  lim=$(ct awk '/^Max realtime priority/ {print $4 "/" $5}' "/proc/$pid/limits")
  fifo=$(loop_thread_rt "$pid")
  if [ "${lim%/*}" -ge "$want" ] 2>/dev/null && [ -n "$fifo" ]; then
    rt_via="LimitRTPRIO"
    check rt-limit 0 "LimitRTPRIO=$(prop trms-plant LimitRTPRIO) applied: the plant has RLIMIT_RTPRIO $lim, loop thread SCHED_FIFO ($fifo)"
    return
  fi
  local cg rt_rt bnd1 why
  cg=$(ct awk -F: '$2 ~ /(^|,)cpu(,|$)/ {print $3}' "/proc/$pid/cgroup")
  rt_rt=$(ct cat "/sys/fs/cgroup/cpu$cg/cpu.rt_runtime_us" 2>/dev/null || echo "n/a (no v1 cpu controller)")
  bnd1=$(awk '/^CapBnd:/ {print $2}' "/proc/$leader/status")
  why="the plant has RLIMIT_RTPRIO $lim although its unit sets LimitRTPRIO=$(prop trms-plant LimitRTPRIO) (systemd clamps a limit it cannot raise, silently); journal: '$(ct journalctl -b --no-pager -o cat -u trms-plant | grep -m1 'SCHED_FIFO')'; cpu cgroup '${cg:-?}' has cpu.rt_runtime_us $rt_rt, so not the cgroup"
  if ! host_has_cap 24; then
    skip rt-limit "$why; cause: this host's capability bounding set lacks CAP_SYS_RESOURCE (CapBnd $(awk '/^CapBnd:/ {print $2}' /proc/self/status), container PID 1 $bnd1), so no process here can raise RLIMIT_RTPRIO above the inherited 0. Going on with deploy/systemd/rt-capability.conf (CAP_SYS_NICE, CAP_IPC_LOCK)"
    local u
    for u in trms-plant trms-observer trms-controller; do
      ct install -D -m 0644 /src/deploy/systemd/rt-capability.conf "/etc/systemd/system/$u.service.d/rt-capability.conf"
    done
    ct systemctl daemon-reload
    restart_stack || note "restart with the rt-capability drop-in failed"
    rt_via="the rt-capability.conf drop-in"
  else
    check rt-limit 1 "$why"
    rt_via="LimitRTPRIO (refused)"
  fi
}

check_rt() {
  local ok=0 want detail="" u pid fifo uid
  want=$(want_prio)
  uid=$(ct id -u trms)
  for u in $units; do
    pid=$(prop "$u" MainPID)
    if [ "${pid:-0}" = 0 ]; then ok=1; detail+=" ${u#trms-}: not running;"; continue; fi
    fifo=$(loop_thread_rt "$pid")
    local puid
    puid=$(ct awk '/^Uid:/ {print $2}' "/proc/$pid/status")
    [ "$puid" = "$uid" ] || { ok=1; note "$u runs as uid $puid"; }
    ct sh -c "grep -E 'Max (realtime priority|locked memory)' /proc/$pid/limits; grep -E '^Cap(Eff|Amb)' /proc/$pid/status" >"$out/rt-$u.txt"
    if [ "$u" = trms-logger ]; then
      [ -z "$fifo" ] || { ok=1; detail+=" logger: $fifo (should have none);"; }
      continue
    fi
    # Exactly one SCHED_FIFO thread (the loop) at the configured priority.
    case "$fifo" in
      *" "*|"") ok=1; detail+=" ${u#trms-}: ${fifo:-none};" ;;
      *":$want") detail+=" ${u#trms-} ${fifo#*:};" ;;
      *) ok=1; detail+=" ${u#trms-}: $fifo;" ;;
    esac
  done
  ct journalctl -b --no-pager -o cat -u 'trms-*' | grep -i -E 'SCHED_FIFO|mlockall' | sort | uniq -c >"$out/rt-warnings.txt"
  # The grant comes from the unit (the same user without it is refused).
  local control
  if ct systemd-run --quiet --wait -p User=trms chrt -f "$want" true >/dev/null 2>&1; then control="granted (!)"; ok=1
  else control="refused"; fi
  check rt "$ok" "SCHED_FIFO $want as uid $uid (trms) through $rt_via, one thread each (tid:name:prio):$detail logger none; user trms outside the units: $control"
}

# The kills: marks (realtime us, taken in the container right before `systemctl kill`).
declare -A mark
# kill_and_wait NAME UNIT SIGNAL TIMEOUT: sends SIGNAL to UNIT, waits for systemd to restart it.
kill_and_wait() {
  local name=$1 u=$2 sig=$3 t=$4 n pid
  n=$(prop "$u" NRestarts); pid=$(prop "$u" MainPID)
  show "$u" "before-$name"
  mark[$name]=$(ct sh -c "date +%s%6N; exec systemctl kill -s $sig $u.service" | head -1)
  wait_for "$t" restarted "$u" "$n" "$pid"
  local rc=$?
  show "$u" "after-$name"
  return $rc
}

# Lets the loop settle between faults (ticks advance, commands back), like the fault tests'
# kills ~3 s apart.
settle() {
  local k
  k=$(plant_tick)
  wait_for 15 ticks_advance "$((k + 1500))"
}

check_watchdog() {
  local ok=0
  kill_and_wait watchdog trms-plant STOP 20 || ok=1
  settle || ok=1
  check watchdog "$ok" "SIGSTOPped plant restarted by systemd (NRestarts $(prop trms-plant NRestarts), new MainPID $(prop trms-plant MainPID)); loop ticking again: tick $(plant_tick)"
}

check_kill() { # check_kill SERVICE
  local ok=0 u="trms-$1"
  kill_and_wait "kill-$1" "$u" KILL 15 || ok=1
  settle || ok=1
  check "kill-$1" "$ok" "SIGKILL: restarted by systemd (NRestarts $(prop "$u" NRestarts), $(prop "$u" ActiveState)/$(prop "$u" SubState)); loop ticking: tick $(plant_tick)"
}

check_stop() {
  local ok=0 u detail=""
  for u in $units; do show "$u" before-stop; done
  mark[stop]=$(now_us)
  ct -t 60 systemctl stop trms.target || { ok=1; note "systemctl stop failed"; }
  # The target's own stop job is done first (it is ordered after the services, so it stops
  # before them) and `systemctl stop` returns then: wait for the four themselves.
  wait_for 30 all_inactive || { ok=1; detail+=" not all inactive 30 s after the stop;"; }
  for u in $units; do
    show "$u" stop
    local st
    st="$(prop "$u" ActiveState) $(prop "$u" Result) $(prop "$u" ExecMainCode) $(prop "$u" ExecMainStatus)"
    # ExecMainCode 1 = CLD_EXITED: the process exited by itself (on SIGTERM), status 0.
    [ "$st" = "inactive success 1 0" ] || { ok=1; detail+=" ${u#trms-}: $st;"; }
  done
  local shm
  shm=$(ct ls -A /dev/shm | grep -v -E '^trms_.*\.global_mgmt$' | tr '\n' ' ')
  ct ls -lA /dev/shm /run/trms/iceoryx2 >"$out/shm-after-stop.txt" 2>&1
  [ -z "$shm" ] || { ok=1; detail+=" /dev/shm left: $shm"; }
  ct cat /var/lib/trms/run/plant.json >"$out/plant.json" 2>/dev/null || { ok=1; detail+=" no plant.json"; }
  ct sh -c 'cd /var/lib/trms/run && for f in *.json; do echo "== $f"; cat "$f"; done' >"$out/summaries.txt" 2>/dev/null
  check stop "$ok" "systemctl stop trms.target: all four inactive, exit status 0 (Result=success)${detail:+;$detail}; /dev/shm: only iceoryx2's node counter ($(ct ls -A /dev/shm | tr '\n' ' '))"
}

check_uninstall() {
  local ok=0
  ct /src/deploy/uninstall.sh >"$out/uninstall.txt" 2>&1 || ok=1
  [ "$(ct systemctl list-unit-files --no-legend 'trms*' | wc -l)" = 0 ] || { ok=1; note "units left"; }
  ct sh -c 'ls /usr/local/bin/trms* /usr/lib/tmpfiles.d/trms.conf /usr/lib/sysusers.d/trms.conf' >/dev/null 2>&1 && { ok=1; note "files left"; }
  ct test -f /etc/trms/stack.toml || { ok=1; note "uninstall removed the configuration"; }
  ct /src/deploy/uninstall.sh --purge >>"$out/uninstall.txt" 2>&1 || ok=1
  ct test -e /etc/trms && { ok=1; note "--purge left /etc/trms"; }
  ct test -e /var/lib/trms && { ok=1; note "--purge left /var/lib/trms"; }
  ct getent passwd trms >/dev/null && { ok=1; note "--purge left user trms"; }
  check uninstall "$ok" "uninstall.sh: units, binaries, tmpfiles/sysusers entries gone, /etc/trms kept; --purge: /etc/trms, /var/lib/trms, user trms gone"
}

# ---------------------------------------------------------------------------------------
# From the journal and plant.json, after the stop: times and detection ticks.

# The tick running at realtime T_US (the plant's schedule t0 + k T on the monotonic clock).
tick_at() { awk -v t="$1" -v off="$offset" -v t0="$t0_ns" -v p="$period_ns" 'BEGIN { printf "%d", ((t - off) * 1000 - t0) / p }'; }

report_times() {
  journal="$out/journal.json"
  ct -t 20 journalctl -b -o json --no-pager >"$journal" 2>/dev/null
  ct -t 20 journalctl -b --no-pager -o short-precise >"$out/journal.txt" 2>/dev/null
  offset=$(mono_offset)
  local first_tick_us="" u
  [ -z "$t0_ns" ] || first_tick_us=$(awk -v t0="$t0_ns" -v off="$offset" 'BEGIN { printf "%.0f", t0 / 1000 + off }')
  local line="start->READY:"
  for u in $units; do line+=" ${u#trms-} $(ms "$t_start" "$(jev "$t_start" "$u" '^Started ')") ms"; done
  if [ -n "$t0_ns" ]; then
    check first-tick 0 "systemctl start -> first tick $(ms "$t_start" "$first_tick_us") ms ($line)"
  else
    check first-tick 1 "no first tick (no checkpoint was written; $line)"
  fi

  # Each fault: signal -> systemd saw the death -> restarted and READY again (journal).
  local f u m died ready
  for f in watchdog kill-plant kill-controller kill-observer kill-logger; do
    case $f in watchdog) u=trms-plant ;; *) u=trms-${f#kill-} ;; esac
    m=${mark[$f]:-}
    [ -n "$m" ] || { check "time-$f" 1 "no mark (the fault was not injected)"; continue; }
    if [ "$f" = watchdog ]; then
      local wd
      wd=$(jev "$m" "$u" 'Watchdog timeout')
      died=$(jev "$m" "$u" 'Main process exited')
      ready=$(jev "$m" "$u" '^Started ')
      # The stages' WatchdogSec is twice the plant's: the hung plant is restarted alone.
      local others="" o t
      for o in trms-observer trms-controller trms-logger; do
        t=$(jev "$m" "$o" 'Watchdog timeout')
        [ -n "$t" ] && [ "$(ms "$m" "$t")" -lt 8000 ] && others+=" ${o#trms-}"
      done
      check time-watchdog "$([ -n "$wd" ] && [ -n "$ready" ] && [ -z "$others" ] && echo 0 || echo 1)" "SIGSTOP -> 'Watchdog timeout' $(ms "$m" "$wd") ms -> exited $(ms "$m" "$died") ms -> READY again $(ms "$m" "$ready") ms; the stages' watchdogs fired too for:${others:- none}"
    else
      died=$(jev "$m" "$u" 'Main process exited, code=killed')
      ready=$(jev "$m" "$u" '^Started ')
      check "time-$f" "$([ -n "$died" ] && [ -n "$ready" ] && echo 0 || echo 1)" "SIGKILL -> exit seen $(ms "$m" "$died") ms -> restarted and READY $(ms "$m" "$ready") ms"
    fi
  done
}

# The stop in the journal: each service deactivated successfully (its main process exited
# by itself with status 0 on SIGTERM) and none failed.
report_stop() {
  local u ok=0 detail="" last=0 t
  for u in $units; do
    t=$(jev "${mark[stop]}" "$u" 'Deactivated successfully')
    [ -n "$t" ] || { ok=1; detail+=" ${u#trms-}: no 'Deactivated successfully';"; continue; }
    [ "$t" -gt "$last" ] && last=$t
    [ -z "$(jev "${mark[stop]}" "$u" 'Failed with result|code=(killed|dumped)|status=[1-9]')" ] || { ok=1; detail+=" ${u#trms-} failed;"; }
  done
  [ "$last" = 0 ] && last=
  check stop-journal "$ok" "all four 'Deactivated successfully', none failed; stop -> last one down $(ms "${mark[stop]}" "$last") ms${detail:+;$detail}"
}

# The plant's safe state after the controller and observer kills (plant.json of the last
# plant process, which ran through both), and its resumes from the checkpoint.
report_plant() {
  local pj="$out/plant.json" maxm
  maxm=$(ct sed -n 's/^max_missed_commands *= *\([0-9]*\).*/\1/p' /etc/trms/stack.toml 2>/dev/null)
  maxm=${maxm:-3}
  [ -s "$pj" ] || { check safe-state 1 "no plant.json"; check resume 1 "no plant.json"; return; }
  local f detail="" ok=0 k ep died
  for f in kill-controller kill-observer; do
    # The tick at which systemd saw the stage die (its SIGCHLD, within ms of the kill).
    died=$(jev "${mark[$f]:-0}" "trms-${f#kill-}" 'Main process exited')
    [ -n "$died" ] || { ok=1; detail+=" ${f#kill-}: no exit in the journal;"; continue; }
    k=$(tick_at "$died")
    # The kill's episode is the outage the plant was in when the stage died: from the last
    # valid command (at or before the death) to the first fresh one after the restart. The
    # episodes the loaded VM causes by itself last a few ticks; this one lasts the restart.
    ep=$(jq -c --argjson k "$k" 'first(.episodes[] | select(.cause == "commands" and .last_valid_tick <= $k and .last_valid_tick >= $k - 50 and ((.exit_tick // 1e18) > $k)))' "$pj")
    if [ -n "$ep" ] && [ "$(echo "$ep" | jq '.detection_ticks')" -le "$maxm" ] && [ "$(echo "$ep" | jq '.exit_tick != null')" = true ]; then
      detail+=" ${f#kill-}: $(echo "$ep" | jq -r --argjson k "$k" '"died at tick ~\($k), last valid command \(.last_valid_tick), safe state at \(.entry_tick) (\(.detection_ticks) ticks), commands back at \(.exit_tick) (outage \(.exit_tick - .last_valid_tick) ticks)"');"
    else
      ok=1; detail+=" ${f#kill-}: died at tick ~$k, episode ${ep:-none};"
    fi
  done
  # The background: safe-state episodes of this process that no kill explains (the loaded VM).
  local n dur
  n=$(jq '.episodes | length' "$pj")
  dur=$(jq '.loop_s | floor' "$pj")
  check safe-state "$ok" "max_missed_commands $maxm;$detail max_detection_ticks $(jq '.max_detection_ticks // .gate.max_detection' "$pj"); the last plant process had $n episodes in ${dur} s, the stop's included"

  local res nres restarts
  res=$(jq -c '.resumes' "$pj"); nres=$(jq '.resumes | length' "$pj")
  restarts=$(grep -h '^NRestarts=' "$out/show-trms-plant-before-stop.txt" | cut -d= -f2)
  local resuming
  resuming=$(grep -c 'resuming at tick' "$out/journal.txt")
  local rok=0
  [ "$nres" = "$restarts" ] && [ "$nres" -ge 2 ] && [ "$resuming" = "$nres" ] || rok=1
  jq -e '.resumes | all(.at_tick > .from_tick)' "$pj" >/dev/null || rok=1
  check resume "$rok" "plant restarted $restarts times (watchdog, SIGKILL), resumed from its checkpoint each time: $res; journal 'resuming at tick' x$resuming; rt.fifo_priority $(jq '.rt.fifo_priority' "$pj")"
}

# ---------------------------------------------------------------------------------------
# End-to-end latency: the stack under systemd beside `trms run` on the host, same length.

e2e_line() { # e2e_line PLANT_JSON
  jq -r '"e2e p50 \(.e2e_us.p50) us, p99 \(.e2e_us.p99) us, p99.9 \(.e2e_us.p999) us, max \(.e2e_us.max) us, deadline misses \(.e2e_us.deadline_misses) of \(.e2e_us.count), missing commands \(.missing_commands // .gate.missing), wake p50/p99 \(.wake_late_us.p50)/\(.wake_late_us.p99) us, fifo \(.rt.fifo_priority)"' "$1"
}

run_e2e() {
  local r ok=0
  # The host runs get the deployment's stack.toml without its paths (trms run sets its own),
  # as shipped (cpu = -1: unpinned) and with the loop threads on CPU 1 (cpu = 1), as the
  # units' CPUAffinity=1 puts them (the logger then is not pinned to CPU 0 as its unit is).
  sed -e 's|^iceoryx_config = .*|iceoryx_config = ""|' "$repo/deploy/etc/trms/stack.toml" >"$out/host-stack.toml"
  sed -e 's|^cpu = .*|cpu = 1|' "$out/host-stack.toml" >"$out/host-stack-cpu1.toml"
  ct sed -i -e 's/^TRMS_SCENARIO=.*/TRMS_SCENARIO=stabilize/' -e "s/^TRMS_DURATION=.*/TRMS_DURATION=$e2e/" /etc/trms/trms.env
  for r in $(seq 1 "$rounds"); do
    ct systemctl reset-failed 'trms-*' >/dev/null 2>&1
    ct sh -c 'rm -rf /var/lib/trms/run/*'
    local ts; ts=$(date -u +%FT%TZ)
    ct -t 30 systemctl start trms.target || ok=1
    # The plant ends the run itself (exit 0, not restarted); the others follow.
    wait_for $((e2e * 2 + 60)) plant_inactive || ok=1
    ct -t 60 systemctl stop trms.target
    ct cat /var/lib/trms/run/plant.json >"$out/e2e-systemd-$r.json" 2>/dev/null || ok=1
    echo "$ts systemd: $(e2e_line "$out/e2e-systemd-$r.json" 2>/dev/null)" >>"$out/e2e.txt"
    local v
    for v in "" -cpu1; do
      ts=$(date -u +%FT%TZ)
      rm -rf "$out/e2e-host$v-$r"
      timeout $((e2e * 2 + 90)) "$bindir/trms" run --scenario stabilize --mode realtime --duration "$e2e" \
        --config "$out/host-stack$v.toml" --json --out "$out/e2e-host$v-$r" >"$out/e2e-host$v-$r.stdout" 2>&1 || ok=1
      cp "$out/e2e-host$v-$r/plant.json" "$out/e2e-host$v-$r.json" 2>/dev/null || ok=1
      echo "$ts host trms run${v:+ (cpu = 1)}: $(e2e_line "$out/e2e-host$v-$r.json" 2>/dev/null)" >>"$out/e2e.txt"
    done
  done
  jq -e '.rt.fifo_priority != null' "$out"/e2e-systemd-*.json >/dev/null 2>&1 || ok=1
  check e2e "$ok" "$rounds x ${e2e} s stabilize, systemd vs host (see $out/e2e.txt):"
  sed 's/^/      /' "$out/e2e.txt"
}

# ---------------------------------------------------------------------------------------

ensure_host_tools
mkdir -p "$out"
: >"$out/checks.log"
if [ "$rebuild" = 1 ] || [ ! -f "$root/.trms-test-root" ]; then build_root; fi
note "root: $(cat "$root/.trms-test-root")"
shm_before=$(ls -A /dev/shm | sort)
mnt_before=$(findmnt -rn -o TARGET,SOURCE | grep -F -e "$root" -e "$cache" -e nspawn -e "$machine"; echo checked)
trap on_exit EXIT
trap 'exit 130' INT TERM

check_boot || exit 1
check_install
check_start
check_loop
check_rt_limit
check_rt
# The plant first (its own plant.json is lost with each process: the last plant process then
# sees the controller and observer kills), each fault after the loop settled again.
check_watchdog
check_kill plant
check_kill controller
check_kill observer
check_kill logger
check_stop
report_times
report_stop
report_plant
[ "$e2e" -gt 0 ] && run_e2e
check_uninstall
