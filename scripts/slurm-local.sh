#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, to try a sweep before a real cluster (and for CI).
#
#   sudo scripts/slurm-local.sh start     # install (if missing), configure, start, wait for the node
#   export SLURM_CONF=/var/lib/torchcoadapt-slurm/slurm.conf   # printed by start and status
#   python -m torchcoadapt.train -m hydra/launcher=slurm resume=auto seed=0,1 ...
#   sudo scripts/slurm-local.sh status
#   sudo scripts/slurm-local.sh stop      # ends only the daemons that start started
#
# Needs root and a Debian-like system (apt-get): Debian's slurmctld, slurmd, slurm-client and
# munge packages. No systemd is needed: each daemon is started directly. Everything the cluster
# writes (slurm.conf, state, spool, logs, PID records) lives in one state directory,
# $TCA_SLURM_DIR (default /var/lib/torchcoadapt-slurm); clients find the cluster through
# SLURM_CONF=$TCA_SLURM_DIR/slurm.conf. No slurmdbd: `sacct` fails (submitit logs "Bypassing
# sacct error" while it polls, harmlessly); `scontrol show job <id>` holds each job's record for
# MinJobAge seconds after it ends. Ports: $TCA_SLURM_PORT (slurmctld, default 6817) and the next one
# (slurmd).
set -euo pipefail

dir=${TCA_SLURM_DIR:-/var/lib/torchcoadapt-slurm}
port=${TCA_SLURM_PORT:-6817}
wait_s=${TCA_SLURM_WAIT_S:-60}
conf=$dir/slurm.conf
node=$(hostname -s)

die() {
    echo "slurm-local: $*" >&2
    exit 1
}

running() { # running <pid-record>: the recorded daemon is alive
    [[ -s $1 ]] && kill -0 "$(cat "$1")" 2>/dev/null
}

install() {
    local missing=()
    command -v munged >/dev/null || [[ -x /usr/sbin/munged ]] || missing+=(munge)
    command -v slurmctld >/dev/null || missing+=(slurmctld)
    command -v slurmd >/dev/null || missing+=(slurmd)
    command -v sbatch >/dev/null || missing+=(slurm-client)
    ((${#missing[@]})) || return 0
    command -v apt-get >/dev/null || die "missing ${missing[*]} and no apt-get to install them"
    echo "slurm-local: installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -q --no-install-recommends "${missing[@]}" >"$dir/log/apt.log" 2>&1 ||
        { apt-get update -q >>"$dir/log/apt.log" 2>&1 &&
            apt-get install -y -q --no-install-recommends "${missing[@]}" >>"$dir/log/apt.log" 2>&1; } ||
        die "apt-get install ${missing[*]} failed (see $dir/log/apt.log)"
}

configure() {
    local cpus mem_mb
    cpus=$(nproc)
    # RealMemory must not exceed what slurmd finds: 80 % of MemTotal, in MB.
    mem_mb=$(awk '/^MemTotal:/ {print int($2 / 1024 * 0.8)}' /proc/meminfo)
    mkdir -p "$dir"/{state,spool,log}
    cat >"$conf.tmp" <<EOF
# Written by scripts/slurm-local.sh; rewritten at each start.
ClusterName=torchcoadapt
SlurmctldHost=$node
SlurmctldPort=$port
SlurmdPort=$((port + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
# A requeued job waits cred_expire + 1 s before it may start again (the old job's credential must
# expire first; started sooner, slurmd kills it: "Job credential revoked"). 120 s by default.
AuthInfo=cred_expire=10
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
# No cgroups here: track processes through /proc, bind no tasks.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
DefMemPerCPU=2000
ReturnToService=2
MpiDefault=none
JobRequeue=1
SchedulerParameters=bf_interval=1
SlurmctldTimeout=30
SlurmdTimeout=30
KillWait=30
NodeName=$node CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$node Default=YES MaxTime=INFINITE State=UP
EOF
    mv "$conf.tmp" "$conf"
}

start_munge() {
    if running "$dir/munged.pid" || pgrep -x munged >/dev/null; then
        return 0 # ours from an earlier start, or the system's own: use it, do not record it
    fi
    mkdir -p /run/munge /var/lib/munge /var/log/munge
    chown munge:munge /run/munge /var/lib/munge /var/log/munge
    chmod 0755 /run/munge
    [[ -s /etc/munge/munge.key ]] || mungekey --create >/dev/null 2>&1 || die "no /etc/munge/munge.key"
    runuser -u munge -- /usr/sbin/munged || die "munged did not start (see /var/log/munge/munged.log)"
    cp /run/munge/munged.pid "$dir/munged.pid"
}

start_daemon() { # start_daemon <name>: slurmctld or slurmd, with our slurm.conf; both daemonise
    local name=$1
    if running "$dir/$name.pid"; then
        return 0
    fi
    pgrep -x "$name" >/dev/null && die "a $name not started by this script is running; stop it first"
    "$name" -f "$conf" || die "$name did not start (see $dir/log/$name.log)"
    for _ in $(seq 50); do
        running "$dir/$name.pid" && return 0
        sleep 0.1
    done
    die "$name wrote no PID file (see $dir/log/$name.log)"
}

node_state() {
    SLURM_CONF=$conf sinfo -h -n "$node" -o %t 2>/dev/null | head -1
}

start() {
    [[ $(id -u) == 0 ]] || die "needs root (it installs packages and starts daemons)"
    mkdir -p "$dir/log"
    install
    if running "$dir/slurmctld.pid" && running "$dir/slurmd.pid" && [[ $(node_state) == idle ]]; then
        echo "slurm-local: already up (node $node idle); export SLURM_CONF=$conf"
        return 0
    fi
    configure
    start_munge
    start_daemon slurmctld
    start_daemon slurmd
    local state="" t0=$SECONDS
    while ((SECONDS - t0 < wait_s)); do
        state=$(node_state)
        [[ $state == idle ]] && break
        [[ $state == down* || $state == drain* ]] &&
            SLURM_CONF=$conf scontrol update nodename="$node" state=resume 2>/dev/null || true
        sleep 0.5
    done
    [[ $state == idle ]] ||
        die "node $node is '${state:-not known}' after ${wait_s} s, not idle (see $dir/log/)"
    echo "slurm-local: node $node idle after $((SECONDS - t0)) s; export SLURM_CONF=$conf"
}

stop() {
    local name pid
    for name in slurmd slurmctld munged; do
        if running "$dir/$name.pid"; then
            pid=$(cat "$dir/$name.pid")
            kill "$pid" 2>/dev/null || true
            for _ in $(seq 100); do
                kill -0 "$pid" 2>/dev/null || break
                sleep 0.1
            done
            kill -0 "$pid" 2>/dev/null && kill -9 "$pid"
            echo "slurm-local: stopped $name ($pid)"
        fi
        rm -f "$dir/$name.pid"
    done
}

status() {
    local name
    for name in munged slurmctld slurmd; do
        if running "$dir/$name.pid"; then
            echo "$name: running ($(cat "$dir/$name.pid"))"
        else
            echo "$name: not started here"
        fi
    done
    if [[ -f $conf ]] && SLURM_CONF=$conf sinfo >/dev/null 2>&1; then
        SLURM_CONF=$conf sinfo
        echo "export SLURM_CONF=$conf"
    else
        echo "no cluster answers at $conf"
        return 1
    fi
}

case ${1:-} in
start) start ;;
stop) stop ;;
status) status ;;
*)
    echo "usage: $0 start|stop|status" >&2
    exit 2
    ;;
esac
