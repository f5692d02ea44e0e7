#!/usr/bin/env bash
# A one-node Slurm on this machine (loopback), to try the sweep's Slurm path without a cluster
# (docs/experiments.md#slurm-on-one-machine). Debian or Ubuntu, as root; no systemd or cgroups needed.
#
#   experiments/slurm/local.sh up                # install (apt) if needed, write the config, start munge + Slurm
#   experiments/slurm/local.sh up --user-signal  # the same with SlurmctldParameters=preempt_send_user_signal
#                                                # (up refuses while jobs are queued or running; --force drops them)
#   experiments/slurm/local.sh user-signal on|off  # preempt_send_user_signal in the running Slurm (reconfigure)
#   experiments/slurm/local.sh status            # sinfo and squeue
#   experiments/slurm/local.sh down              # stop the daemons (by their pid files)
#
# Two partitions: `debug` (the default) and `high`, whose jobs pre-empt debug's (PreemptMode=REQUEUE, GraceTime
# $GRACE s, default 30): `sbatch -p high -c $(nproc) --wrap 'sleep 5'` pre-empts whatever runs in debug.
# It writes /etc/slurm/slurm.conf and refuses to replace one that it did not write.
set -euo pipefail

CONF=/etc/slurm/slurm.conf
MARK="# written by experiments/slurm/local.sh"
GRACE=${GRACE:-30}
SPOOL=/var/lib/slurm
LOGS=/var/log/slurm

die() { echo "local.sh: $*" >&2; exit 1; }

stop_pid() {  # stop the daemon whose pid file is $1, if it runs
    local pid
    [ -f "$1" ] || return 0
    pid=$(cat "$1")
    if kill -0 "$pid" 2>/dev/null; then
        kill "$pid"
        for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    fi
    rm -f "$1"
}

install() {
    command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v sbatch >/dev/null \
        && command -v munged >/dev/null && return 0
    command -v apt-get >/dev/null || die "no apt-get: install slurmctld, slurmd, slurm-client and munge yourself"
    echo "local.sh: installing slurmctld slurmd slurm-client munge (apt)" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        slurmctld slurmd slurm-client munge >/dev/null \
        || { apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
             --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null; } \
        || die "apt-get install failed"
}

write_conf() {  # $1: "yes" for preempt_send_user_signal (the line is written commented out otherwise)
    local host cpus mem comment="#"
    [ -n "$1" ] && comment=""
    host=$(hostname -s)
    cpus=$(nproc)
    mem=$(slurmd -C | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p')
    mem=$(( mem * 9 / 10 ))  # at most what slurmd finds, or the node is drained
    if [ -f "$CONF" ] && ! grep -qF "$MARK" "$CONF"; then
        die "$CONF exists and was not written by this script: leaving it (and this machine's Slurm) alone"
    fi
    mkdir -p "$SPOOL/slurmctld" "$SPOOL/slurmd" "$LOGS"
    chown slurm:slurm "$SPOOL/slurmctld" "$SPOOL/slurmd" "$LOGS"
    cat > "$CONF" <<CONFEOF
$MARK
ClusterName=local
SlurmctldHost=$host(127.0.0.1)
AuthType=auth/munge
CredType=cred/munge
SlurmUser=slurm
SlurmdUser=root
SlurmctldPort=6817
SlurmdPort=6818
StateSaveLocation=$SPOOL/slurmctld
SlurmdSpoolDir=$SPOOL/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
# no cgroups in containers and small VMs
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
DefMemPerCPU=1024
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
ReturnToService=2
JobRequeue=1
PreemptType=preempt/partition_prio
PreemptMode=REQUEUE
${comment}SlurmctldParameters=preempt_send_user_signal
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP PriorityTier=1 GraceTime=$GRACE
PartitionName=high Nodes=$host MaxTime=INFINITE State=UP PriorityTier=10 PreemptMode=OFF
CONFEOF
}

start_munge() {
    if [ -f /run/munge/munged.pid ] && kill -0 "$(cat /run/munge/munged.pid)" 2>/dev/null; then return 0; fi
    mkdir -p /run/munge && chown munge:munge /run/munge
    [ -f /etc/munge/munge.key ] || die "no /etc/munge/munge.key (the munge package makes one)"
    runuser -u munge -- /usr/sbin/munged
    munge -n | unmunge >/dev/null || die "munge does not work"
}

up() {
    local params="" force="" arg jobs
    for arg in "$@"; do
        case "$arg" in
            --user-signal) params=yes ;;
            --force) force=yes ;;
            *) echo "local.sh: up takes --user-signal and --force, not $arg" >&2; exit 2 ;;
        esac
    done
    # a running Slurm's queue: up restarts the daemons without their job state (slurmctld -c), which drops it
    jobs=$(squeue -h -o %i 2>/dev/null | wc -l) || jobs=0
    if [ "$jobs" -gt 0 ] && [ -z "$force" ]; then
        echo "local.sh: $jobs jobs queued or running (squeue); up would drop them: wait, scancel them, or up --force" >&2
        exit 2
    fi
    [ "$(id -u)" = 0 ] || die "run as root (it installs packages and starts daemons)"
    install
    stop_pid /run/slurmd.pid
    stop_pid /run/slurmctld.pid
    write_conf "$params"
    start_munge
    slurmctld -c  # -c: without an earlier start's job state
    slurmd
    for _ in $(seq 100); do
        state=$(sinfo -h -N -o %t 2>/dev/null | head -1)
        case "$state" in idle|mix|alloc)
            echo "local.sh: Slurm up: node $(hostname -s) $state, partitions debug (default) and high" \
                 "${params:+(preempt_send_user_signal)}" >&2
            return 0 ;;
        esac
        sleep 0.2
    done
    die "the node did not come up (sinfo: ${state:-nothing}); logs in $LOGS"
}

down() {
    stop_pid /run/slurmd.pid
    stop_pid /run/slurmctld.pid
    echo "local.sh: Slurm stopped (munge left running)" >&2
}

user_signal() {  # on | off: pre-emption sends the job's --signal (USR2) instead of SIGTERM, or not
    grep -qF "$MARK" "$CONF" 2>/dev/null || die "no $CONF written by this script: run $0 up first"
    case "$1" in
        on) sed -i 's/^#SlurmctldParameters=/SlurmctldParameters=/' "$CONF" ;;
        off) sed -i 's/^SlurmctldParameters=/#SlurmctldParameters=/' "$CONF" ;;
        *) die "user-signal on|off" ;;
    esac
    scontrol reconfigure
    echo "local.sh: $(scontrol show config | grep -i '^SlurmctldParameters' | tr -s ' ')" >&2
}

case "${1:-}" in
    up) shift; up "$@" ;;
    user-signal) user_signal "${2:-}" ;;
    down) down ;;
    status) sinfo; squeue ;;
    *) echo "usage: $0 up [--user-signal] [--force] | status | down" >&2; exit 2 ;;
esac
