#!/usr/bin/env bash
# A one-machine Slurm cluster (Debian's slurm-wlm and munge) in a scratch folder, for the
# tests: `local-cluster.sh start DIR` starts munged, slurmctld and slurmd with their state,
# logs and pid files in DIR and waits until the node is idle; it prints the SLURM_CONF to
# export. `local-cluster.sh stop DIR` stops what start started, by the pids it recorded.
# Needs root (the daemons run as root, as Debian's packages expect) and the packages:
# `apt-get install -y slurm-wlm` (the project's test.sh installs them when missing).
set -euo pipefail

usage() { echo "usage: $0 start|stop SCRATCH_DIR" >&2; exit 2; }
[ $# -eq 2 ] || usage
action=$1
scratch=$(mkdir -p "$2" && cd "$2" && pwd)
conf="$scratch/slurm.conf"

stop() {
  for pidfile in "$scratch/slurmd.pid" "$scratch/slurmctld.pid" "$scratch/munged.pid"; do
    if [ -s "$pidfile" ]; then
      pid=$(cat "$pidfile")
      kill "$pid" 2>/dev/null || true
      for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
      kill -9 "$pid" 2>/dev/null || true
      rm -f "$pidfile"
    fi
  done
}

start() {
  for cmd in munged slurmctld slurmd sbatch scontrol sinfo; do
    command -v "$cmd" >/dev/null 2>&1 || [ -x "/usr/sbin/$cmd" ] || { echo "$cmd is missing: apt-get install -y slurm-wlm" >&2; exit 1; }
  done
  [ "$(id -u)" -eq 0 ] || { echo "the local cluster's daemons need root" >&2; exit 1; }
  mkdir -p "$scratch/state" "$scratch/spool" "$scratch/munge"
  # munge: its own key, socket and pid in the scratch folder, run as the munge user.
  chown munge: "$scratch/munge"
  chmod 755 "$scratch/munge"
  if [ ! -s "$scratch/munge/munge.key" ]; then
    dd if=/dev/urandom of="$scratch/munge/munge.key" bs=1024 count=1 status=none
    chown munge: "$scratch/munge/munge.key"
    chmod 400 "$scratch/munge/munge.key"
  fi
  local socket="$scratch/munge/munge.socket"
  runuser -u munge -- /usr/sbin/munged --key-file="$scratch/munge/munge.key" --socket="$socket" \
    --pid-file="$scratch/munge/munged.pid" --log-file="$scratch/munge/munged.log" --seed-file="$scratch/munge/munged.seed"
  for _ in $(seq 50); do [ -s "$scratch/munge/munged.pid" ] && break; sleep 0.1; done
  cp "$scratch/munge/munged.pid" "$scratch/munged.pid"
  local host
  host=$(hostname)
  cat > "$conf" <<CONF
ClusterName=local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$socket
CredType=cred/munge
StateSaveLocation=$scratch/state
SlurmdSpoolDir=$scratch/spool
SlurmctldPidFile=$scratch/slurmctld.pid
SlurmdPidFile=$scratch/slurmd.pid
SlurmctldLogFile=$scratch/ctld.log
SlurmdLogFile=$scratch/d.log
SlurmctldPort=${SLURMCTLD_PORT:-16817}
SlurmdPort=${SLURMD_PORT:-16818}
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
MinJobAge=600
NodeName=$host CPUs=$(nproc) State=UNKNOWN
PartitionName=main Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
  export SLURM_CONF="$conf"
  /usr/sbin/slurmctld -f "$conf"
  /usr/sbin/slurmd -f "$conf"
  for _ in $(seq 100); do
    if sinfo -h -o %t 2>/dev/null | grep -qx idle; then
      echo "SLURM_CONF=$conf"
      return 0
    fi
    sleep 0.2
  done
  echo "the local cluster did not come up; see $scratch/ctld.log and $scratch/d.log" >&2
  stop
  exit 1
}

case "$action" in
  start) start ;;
  stop) stop ;;
  *) usage ;;
esac
