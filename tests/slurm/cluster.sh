#!/usr/bin/env bash
# A throw-away one-node SLURM cluster on localhost, for testing the slurm profile.
#
#   tests/slurm/cluster.sh start STATE_DIR   install (Debian, as root) and start munged,
#                                            slurmctld and slurmd; prints `export SLURM_CONF=...`
#   tests/slurm/cluster.sh stop STATE_DIR    stop the daemons started from STATE_DIR
#   tests/slurm/cluster.sh link STATE_DIR    only link the system config (tests/test_slurm_harness.py)
#
# Everything (config, keys, sockets, spool, logs) lives in STATE_DIR; the system's munge
# is not used. The one thing outside it: /etc/slurm/slurm.conf becomes a link to the
# test cluster's config while it runs, because the slurm executor's job steps drop
# $SLURM_CONF before calling srun; a slurm.conf that is not such a link is never touched
# (the test then skips). Exit status 77 = cannot run here (not root, no apt, a real
# SLURM config, daemons do not come up): the caller skips, and says why.
#
# Settings that work in a container (measured on Debian 12, SLURM 22.05): process
# tracking by /proc (no cgroups), no task plugin, no accounting database. One fake GPU
# (a GRES with a count and no device file) lets GPU rules' `--gpus` requests schedule.
# The node declares at least MIN_CPUS cpus and MIN_MEM_MB memory (config_overrides), so
# that the profile's cluster-sized requests fit on a small machine.
set -euo pipefail

ACTION=${1:?usage: cluster.sh start|stop STATE_DIR}
STATE=$(mkdir -p "${2:?usage: cluster.sh start|stop STATE_DIR}" && cd "$2" && pwd)
MIN_CPUS=${MIN_CPUS:-1}
MIN_MEM_MB=${MIN_MEM_MB:-1000}
GPUS=${GPUS:-1}
PACKAGES="slurmctld slurmd slurm-client munge"
NODE=$(hostname -s)
CONF="$STATE/etc/slurm.conf"
SYSTEM_CONF=${CLUSTER_SYSTEM_CONF:-/etc/slurm/slurm.conf}  # overridden by the harness's own test
SOCKET="$STATE/munge/munge.socket"

skip() { echo "SKIP: $*" >&2; exit 77; }

free_port() {
    python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

install_slurm() {
    local missing=""
    for cmd in munged slurmctld slurmd sbatch squeue sinfo srun; do
        command -v "$cmd" >/dev/null 2>&1 || PATH="$PATH:/usr/sbin" command -v "$cmd" >/dev/null 2>&1 \
            || missing="$missing $cmd"
    done
    [ -z "$missing" ] && return 0
    [ "$(id -u)" = 0 ] || skip "SLURM is not installed (missing:$missing) and this is not root"
    command -v apt-get >/dev/null || skip "SLURM is not installed (missing:$missing) and there is no apt-get"
    echo "installing $PACKAGES (missing:$missing)" >&2
    { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $PACKAGES; } \
        >"$STATE/apt.log" 2>&1 || { tail -20 "$STATE/apt.log" >&2; skip "apt-get install $PACKAGES failed"; }
}

write_config() {
    local cpus mem_mb
    cpus=$(nproc)
    mem_mb=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 512 ))
    (( cpus < MIN_CPUS )) && cpus=$MIN_CPUS
    (( mem_mb < MIN_MEM_MB )) && mem_mb=$MIN_MEM_MB
    mkdir -p "$STATE"/{etc,ctld,spool,log,munge}
    local gres="" gres_types=""
    if (( GPUS > 0 )); then
        gres="Gres=gpu:$GPUS"
        gres_types="GresTypes=gpu"
        # /dev/null as the "device": slurmd counts a GPU only with a File; task/none
        # constrains nothing, so jobs simply see no CUDA device.
        for i in $(seq 1 "$GPUS"); do echo "NodeName=$NODE Name=gpu File=/dev/null"; done \
            >"$STATE/etc/gres.conf"
    fi
    cat >"$CONF" <<CONF
ClusterName=clothreg-test
SlurmctldHost=$NODE(127.0.0.1)
SlurmctldPort=$(free_port)
SlurmdPort=$(free_port)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$SOCKET
CredType=cred/munge
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/spool
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SlurmdParameters=config_overrides
MpiDefault=none
ReturnToService=2
MinJobAge=600
KillWait=5
InactiveLimit=0
MailProg=/bin/true
$gres_types
NodeName=$NODE NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb $gres State=UNKNOWN
PartitionName=debug Nodes=$NODE Default=YES MaxTime=INFINITE State=UP
CONF
}

start_munge() {
    local key="$STATE/munge/munge.key"
    [ -f "$key" ] || { dd if=/dev/urandom of="$key" bs=1024 count=1 status=none; chmod 400 "$key"; }
    chmod 700 "$STATE/munge"
    /usr/sbin/munged --force --socket="$SOCKET" --key-file="$key" --pid-file="$STATE/munge/munged.pid" \
        --log-file="$STATE/log/munged.log" --seed-file="$STATE/munge/munged.seed" \
        || skip "munged does not start: $(tail -3 "$STATE/log/munged.log" 2>/dev/null)"
    munge -S "$SOCKET" -n | unmunge -S "$SOCKET" >/dev/null || skip "munge does not work"
}

wait_idle() {
    local state=""
    for _ in $(seq 1 120); do
        state=$(SLURM_CONF="$CONF" sinfo -h -n "$NODE" -o %T 2>/dev/null || true)
        case "$state" in
            idle) return 0 ;;
            *drain*|*inval*) [ -n "$state" ] && sleep 2 && break ;;
        esac
        sleep 0.5
    done
    echo "--- slurmctld.log" >&2; tail -15 "$STATE/log/slurmctld.log" >&2 || true
    echo "--- slurmd.log" >&2; tail -15 "$STATE/log/slurmd.log" >&2 || true
    stop
    skip "node $NODE did not become idle within 60 s (state: '${state:-unknown}')"
}

# Whether the test cluster of a state folder still runs: a killed test run leaves its link
# and state folder behind, with its slurmctld gone; only then is the link taken over.
cluster_running() {
    local pidfile="$1/slurmctld.pid"
    [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null
}

link_system_conf() {
    if [ -e "$SYSTEM_CONF" ] || [ -L "$SYSTEM_CONF" ]; then
        local target
        target=$(readlink "$SYSTEM_CONF" || true)
        case "$target" in
            */etc/slurm.conf) [ -e "$target" ] && [ "$target" != "$CONF" ] \
                && cluster_running "${target%/etc/slurm.conf}" \
                && skip "$SYSTEM_CONF links to another running test cluster ($target)" ;;
            *) skip "$SYSTEM_CONF exists (a real SLURM installation): not touching it" ;;
        esac
        rm -f "$SYSTEM_CONF"
    fi
    mkdir -p "$(dirname "$SYSTEM_CONF")"
    ln -s "$CONF" "$SYSTEM_CONF"
}

start() {
    install_slurm
    [ "$(id -u)" = 0 ] || skip "the SLURM daemons of the test cluster run as root, and this is not root"
    stop 2>/dev/null || true
    write_config
    link_system_conf
    start_munge
    /usr/sbin/slurmctld -f "$CONF" || { stop; skip "slurmctld does not start: $(tail -3 "$STATE/log/slurmctld.log")"; }
    /usr/sbin/slurmd -f "$CONF" -N "$NODE" || { stop; skip "slurmd does not start: $(tail -3 "$STATE/log/slurmd.log")"; }
    wait_idle
    echo "export SLURM_CONF=$CONF"
}

stop_pidfile() {
    local pidfile=$1 pid
    [ -f "$pidfile" ] || return 0
    pid=$(cat "$pidfile")
    if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
        kill "$pid" 2>/dev/null || true
        for _ in $(seq 1 40); do kill -0 "$pid" 2>/dev/null || break; sleep 0.25; done
        kill -9 "$pid" 2>/dev/null || true
    fi
    rm -f "$pidfile"
}

stop() {
    stop_pidfile "$STATE/slurmd.pid"
    stop_pidfile "$STATE/slurmctld.pid"
    stop_pidfile "$STATE/munge/munged.pid"
    if [ "$(readlink "$SYSTEM_CONF" 2>/dev/null)" = "$CONF" ]; then rm -f "$SYSTEM_CONF"; fi
}

case "$ACTION" in
    start) start ;;
    stop) stop ;;
    link) link_system_conf ;;  # the system config's link alone (what start does first)
    *) echo "usage: cluster.sh start|stop|link STATE_DIR" >&2; exit 2 ;;
esac
