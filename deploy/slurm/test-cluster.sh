#!/usr/bin/env bash
# A single-node SLURM on this machine, from the distribution's packages, to test
# `amps sweep --backend slurm` against: munged, slurmctld and slurmd, all run as root with their
# configuration, keys, sockets, spool, logs and pid files in one folder (nothing under /etc is
# changed), on their own ports.
#
#   deploy/slurm/test-cluster.sh install      # apt-get install slurmctld slurmd slurm-client munge
#   deploy/slurm/test-cluster.sh up DIR       # start the daemons, wait for the node to be idle
#   . DIR/env                                 # SLURM_CONF for sbatch, squeue, scontrol, srun
#   deploy/slurm/test-cluster.sh down DIR     # cancel its jobs, stop the daemons it started
#   deploy/slurm/test-cluster.sh status DIR
#
# Environment: AMPS_SLURM_PORT (default 6917; slurmd listens on the next port),
# AMPS_SLURM_TIMEOUT (seconds each wait may take, default 60).
# Checked with Debian 12's slurm-wlm 22.05 and munge 0.5.15: no accounting daemon (so no sacct),
# ProctrackType=proctrack/linuxproc and TaskPlugin=task/none (no cgroups needed).
# AuthInfo's cred_expire=10: a requeued task may start again after 10 s (SLURM's default, 120).
set -euo pipefail

PACKAGES=(slurmctld slurmd slurm-client munge)
PORT="${AMPS_SLURM_PORT:-6917}"
TIMEOUT="${AMPS_SLURM_TIMEOUT:-60}"

die() {
    echo "test-cluster: $*" >&2
    exit 1
}

usage() {
    sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
}

have_binaries() {
    local b
    for b in munged slurmctld slurmd sbatch squeue scontrol srun; do
        command -v "$b" >/dev/null 2>&1 || PATH="$PATH:/usr/sbin:/sbin" command -v "$b" >/dev/null 2>&1 || return 1
    done
}

# Wait up to TIMEOUT seconds for a command to succeed; on time out print what it last said.
wait_for() {
    local what="$1"
    shift
    local deadline=$((SECONDS + TIMEOUT)) out=""
    until out="$("$@" 2>&1)"; do
        if ((SECONDS >= deadline)); then
            echo "test-cluster: timed out after ${TIMEOUT}s waiting for $what: $out" >&2
            return 1
        fi
        sleep 0.5
    done
}

pid_alive() {
    [[ -f "$1" ]] && kill -0 "$(cat "$1")" 2>/dev/null
}

log_tail() {
    [[ -f "$1" ]] && tail -n 15 "$1" | sed 's/^/    /' >&2 || true
}

cmd_install() {
    if have_binaries; then
        echo "test-cluster: slurm and munge are installed"
        return 0
    fi
    [[ $EUID -eq 0 ]] || die "installing ${PACKAGES[*]} needs root (apt-get)"
    command -v apt-get >/dev/null || die "no apt-get: install ${PACKAGES[*]} by hand"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${PACKAGES[@]}" >/dev/null
    have_binaries || die "installed ${PACKAGES[*]} but a binary is still missing"
    echo "test-cluster: installed ${PACKAGES[*]}"
}

write_conf() {
    local dir="$1" host cpus mem_mb
    host="$(hostname -s)"
    cpus="$(nproc)"
    mem_mb=$(($(awk '/^MemTotal:/ {print $2}' /proc/meminfo) / 1024 * 9 / 10))
    cat >"$dir/slurm.conf" <<EOF
# Written by deploy/slurm/test-cluster.sh: a one-node test cluster.
ClusterName=amps-test
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=$PORT
SlurmdPort=$((PORT + 1))
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$dir/munge/munge.socket,cred_expire=10
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool/%n
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
MailProg=/bin/true
MinJobAge=600
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
    cat >"$dir/env" <<EOF
export SLURM_CONF=$dir/slurm.conf
export PATH="\$PATH:/usr/sbin:/sbin"
EOF
}

cmd_up() {
    local dir="$1"
    have_binaries || die "slurm or munge is not installed: run '$0 install' (as root)"
    [[ $EUID -eq 0 ]] || die "the test cluster's daemons run as root"
    export PATH="$PATH:/usr/sbin:/sbin"
    mkdir -p "$dir"
    dir="$(cd "$dir" && pwd)"
    if pid_alive "$dir/slurmctld.pid" || pid_alive "$dir/slurmd.pid" || pid_alive "$dir/munge/munged.pid"; then
        die "a test cluster already runs from $dir: '$0 down $dir' first"
    fi
    chmod 700 "$dir"
    rm -rf "$dir/state" "$dir/spool" "$dir/log" "$dir/munge"
    mkdir -p "$dir/state" "$dir/spool" "$dir/log" "$dir/munge"
    chmod 700 "$dir/munge"
    write_conf "$dir"
    export SLURM_CONF="$dir/slurm.conf"

    [[ -f "$dir/munge.key" ]] || dd if=/dev/urandom of="$dir/munge.key" bs=1024 count=1 status=none
    chmod 400 "$dir/munge.key"
    munged --force --key-file="$dir/munge.key" --socket="$dir/munge/munge.socket" \
        --pid-file="$dir/munge/munged.pid" --log-file="$dir/munge/munged.log" \
        --seed-file="$dir/munge/munged.seed" ||
        { log_tail "$dir/munge/munged.log"; die "munged did not start"; }
    wait_for "munged" munge --socket="$dir/munge/munge.socket" -n ||
        { log_tail "$dir/munge/munged.log"; die "munged does not answer"; }

    slurmctld -c -f "$dir/slurm.conf" ||
        { log_tail "$dir/log/slurmctld.log"; die "slurmctld did not start"; }
    wait_for "slurmctld" scontrol ping ||
        { log_tail "$dir/log/slurmctld.log"; die "slurmctld does not answer"; }
    slurmd -f "$dir/slurm.conf" ||
        { log_tail "$dir/log/slurmd.log"; die "slurmd did not start"; }
    wait_for "the node to be idle" node_idle ||
        { log_tail "$dir/log/slurmd.log"; log_tail "$dir/log/slurmctld.log"; die "the node is not idle"; }
    echo "test-cluster: up in $dir (. $dir/env for SLURM_CONF); $(sinfo -h -N -o '%N %c CPUs %m MB %t')"
}

node_idle() {
    local state
    state="$(sinfo -h -N -o %t)"
    [[ "$state" == idle* ]] || { echo "node state: ${state:-none}"; return 1; }
}

no_jobs() {
    local jobs
    jobs="$(squeue -h -o %A)"
    [[ -z "$jobs" ]] || { echo "jobs left: $jobs"; return 1; }
}

stop_pid() {
    local file="$1" name="$2" pid deadline
    pid_alive "$file" || return 0
    pid="$(cat "$file")"
    kill -TERM "$pid" 2>/dev/null || true
    deadline=$((SECONDS + TIMEOUT))
    while kill -0 "$pid" 2>/dev/null; do
        if ((SECONDS >= deadline)); then
            echo "test-cluster: $name ($pid) did not stop in ${TIMEOUT}s: killing it" >&2
            kill -KILL "$pid" 2>/dev/null || true
            break
        fi
        sleep 0.2
    done
    echo "test-cluster: stopped $name ($pid)"
}

cmd_down() {
    local dir="$1"
    [[ -d "$dir" ]] || die "no test cluster folder $dir"
    dir="$(cd "$dir" && pwd)"
    export PATH="$PATH:/usr/sbin:/sbin" SLURM_CONF="$dir/slurm.conf"
    if pid_alive "$dir/slurmctld.pid"; then
        # the jobs' steps outlive slurmd: end them first, through the controller
        local jobs
        jobs="$(squeue -h -o %A 2>/dev/null || true)"
        if [[ -n "$jobs" ]]; then
            # shellcheck disable=SC2086
            scancel $jobs || true
            wait_for "the cancelled jobs to end" no_jobs || true
        fi
    fi
    stop_pid "$dir/slurmd.pid" slurmd
    stop_pid "$dir/slurmctld.pid" slurmctld
    stop_pid "$dir/munge/munged.pid" munged
}

cmd_status() {
    local dir="$1" file
    for file in "$dir/munge/munged.pid" "$dir/slurmctld.pid" "$dir/slurmd.pid"; do
        if pid_alive "$file"; then
            echo "$(basename "$file" .pid): running ($(cat "$file"))"
        else
            echo "$(basename "$file" .pid): not running"
        fi
    done
    if pid_alive "$dir/slurmctld.pid"; then
        SLURM_CONF="$dir/slurm.conf" PATH="$PATH:/usr/sbin:/sbin" sinfo -N
    fi
}

case "${1:-}" in
install) cmd_install ;;
up) [[ $# -eq 2 ]] || usage; cmd_up "$2" ;;
down) [[ $# -eq 2 ]] || usage; cmd_down "$2" ;;
status) [[ $# -eq 2 ]] || usage; cmd_status "$2" ;;
*) usage ;;
esac
