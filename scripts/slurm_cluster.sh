#!/usr/bin/env bash
# A one-node SLURM cluster in a folder, for trying `+launcher=slurm` and `moedrive study --launcher slurm` on one
# machine (and for the `slurm` tests, tests/slurm/conftest.py). Needs Debian's slurm-wlm and munge packages
# (apt-get install -y slurm-wlm munge) and root (SlurmUser=root).
#
#   scripts/slurm_cluster.sh start DIR    # munged, slurmctld, slurmd; prints `export SLURM_CONF=DIR/slurm.conf`
#   eval "$(scripts/slurm_cluster.sh env DIR)"
#   sbatch --wrap hostname; moedrive fit -m ... +launcher=slurm hydra.launcher.partition=debug ...
#   scripts/slurm_cluster.sh stop DIR     # stops the three daemons by their pids, waits until they are gone
#
# Everything (munge key and socket, slurm.conf, state, spool, logs, pid files) lives in DIR; nothing outside it
# is written. Ports are chosen free at start. The node has this machine's CPUs and memory (slurmd -C), partition
# `debug`, no accounting (submitit's sacct calls fail and it says so; harmless). A requeued job (preemption,
# time limit) may start again 10 s later (AuthInfo cred_expire; SLURM's default is 120 s).
set -euo pipefail

usage() {
    echo "usage: $0 start|stop|env|status DIR" >&2
    exit 2
}
[ $# -eq 2 ] || usage
action=$1
dir=$(mkdir -p "$2" && cd "$2" && pwd)
conf=$dir/slurm.conf

free_port() {
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

pid_alive() { [ -n "${1:-}" ] && kill -0 "$1" 2>/dev/null; }

read_pid() { [ -f "$1" ] && tr -d ' \n' <"$1" || true; }

start() {
    for binary in munged mungekey slurmctld slurmd sinfo; do
        command -v "$binary" >/dev/null || {
            echo "$0: $binary not found (apt-get install -y slurm-wlm munge)" >&2
            exit 1
        }
    done
    [ "$(id -u)" -eq 0 ] || {
        echo "$0: run as root (SlurmUser=root)" >&2
        exit 1
    }
    mkdir -p "$dir"/{munge,state,spool,log}
    chmod 700 "$dir/munge"
    # munge: a key of its own, its socket and pid in DIR
    [ -f "$dir/munge/munge.key" ] || mungekey --create --keyfile="$dir/munge/munge.key"
    chmod 400 "$dir/munge/munge.key"
    munged --force --key-file="$dir/munge/munge.key" --socket="$dir/munge/munge.socket" \
        --pid-file="$dir/munge/munged.pid" --log-file="$dir/log/munged.log" --seed-file="$dir/munge/munged.seed"

    local node ctld_port slurmd_port
    node=$(slurmd -C | head -1 | sed 's/ UpTime.*//')
    ctld_port=$(free_port)
    slurmd_port=$(free_port)
    local host=${node#NodeName=}
    host=${host%% *}
    cat >"$conf" <<EOF
# one-node cluster written by scripts/slurm_cluster.sh
ClusterName=moedrive
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
AuthType=auth/munge
CredType=cred/munge
# cred_expire: also how long a requeued job waits before it may start again (default 120 s)
AuthInfo=socket=$dir/munge/munge.socket,cred_expire=10
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/backfill
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
ReturnToService=2
JobRequeue=1
KillWait=5
MinJobAge=300
InactiveLimit=0
SlurmctldTimeout=30
SlurmdTimeout=30
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
    export SLURM_CONF=$conf
    slurmctld -f "$conf"
    slurmd -f "$conf"
    # ready when the node is idle (a job submitted now would start at once)
    for _ in $(seq 1 60); do
        if sinfo -h -N -o '%t' 2>/dev/null | grep -q '^idle'; then
            echo "export SLURM_CONF=$conf"
            return 0
        fi
        sleep 0.5
    done
    echo "$0: the node did not become idle in 30 s; see $dir/log/" >&2
    sinfo -N -l >&2 || true
    exit 1
}

stop() {
    local pids=()
    for file in "$dir/slurmd.pid" "$dir/slurmctld.pid" "$dir/munge/munged.pid"; do
        local pid
        pid=$(read_pid "$file")
        if pid_alive "$pid"; then
            kill -TERM "$pid"
            pids+=("$pid")
        fi
    done
    for _ in $(seq 1 100); do
        local alive=0
        for pid in "${pids[@]}"; do pid_alive "$pid" && alive=1; done
        [ $alive -eq 0 ] && return 0
        sleep 0.1
    done
    for pid in "${pids[@]}"; do pid_alive "$pid" && kill -KILL "$pid"; done
    sleep 0.5
    for pid in "${pids[@]}"; do
        if pid_alive "$pid"; then
            echo "$0: pid $pid is still alive" >&2
            exit 1
        fi
    done
}

case $action in
start) start ;;
stop) stop ;;
env) echo "export SLURM_CONF=$conf" ;;
status) SLURM_CONF=$conf sinfo -N -l ;;
*) usage ;;
esac
