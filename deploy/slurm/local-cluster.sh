#!/usr/bin/env bash
# A single-node Slurm cluster on this machine, for the suite's test of deploy/slurm (and for trying
# the launchers by hand): Debian's slurm-wlm 22.05 and munge, slurmctld and slurmd on this host as
# root, munge auth, proctrack/linuxproc, task/none, select/cons_tres.
#   deploy/slurm/local-cluster.sh start DIR   installs the packages if missing, writes DIR/slurm.conf,
#                                             starts munged, slurmctld and slurmd, waits for the node
#   deploy/slurm/local-cluster.sh stop DIR    stops the daemons it started
# Then: export SLURM_CONF=DIR/slurm.conf and use sbatch, squeue, scontrol as usual.
set -euo pipefail
cmd="${1:?start or stop}"
dir="$(mkdir -p "${2:?give a folder for the cluster state}" && cd "$2" && pwd)"
host="$(hostname -s)"

stop() {
  for d in slurmd slurmctld; do
    if [ -s "$dir/$d.pid" ]; then kill "$(cat "$dir/$d.pid")" 2>/dev/null || true; fi
  done
  sleep 1
  for d in slurmd slurmctld; do
    if [ -s "$dir/$d.pid" ]; then kill -9 "$(cat "$dir/$d.pid")" 2>/dev/null || true; rm -f "$dir/$d.pid"; fi
  done
  if [ -s "$dir/munged.pid" ]; then kill "$(cat "$dir/munged.pid")" 2>/dev/null || true; rm -f "$dir/munged.pid"; fi
}

if [ "$cmd" = stop ]; then
  stop
  exit 0
fi
[ "$cmd" = start ] || { echo "usage: $0 start|stop DIR" >&2; exit 2; }

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  if [ "$(id -u)" != 0 ]; then echo "error: slurm-wlm and munge are missing; install them as root" >&2; exit 1; fi
  echo "installing slurm-wlm and munge" >&2
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi
[ -s /etc/munge/munge.key ] || { /usr/sbin/mungekey --create --force >/dev/null 2>&1 || dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=128 2>/dev/null; chown munge:munge /etc/munge/munge.key; chmod 400 /etc/munge/munge.key; }
mkdir -p "$dir/state" "$dir/spool" /run/munge
chown munge:munge /run/munge 2>/dev/null || true
stop
# munged: its own socket and pid under DIR, so it never meets a system munged.
/usr/sbin/munged --force --socket="$dir/munge.socket" --pid-file="$dir/munged.pid" \
  --log-file="$dir/munged.log" --seed-file="$dir/munged.seed"
kb=$(awk '/MemTotal/ {print $2}' /proc/meminfo)
mem=$((kb / 1024 - 2048))
cpus=$(nproc)
ctld_port=$((6900 + RANDOM % 50 * 2))
slurmd_port=$((7900 + RANDOM % 50 * 2))
cat > "$dir/slurm.conf" <<EOF
ClusterName=h2r-local
SlurmctldHost=$host
AuthType=auth/munge
AuthInfo=socket=$dir/munge.socket
CredType=cred/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
ReturnToService=2
MpiDefault=none
JobCompType=jobcomp/none
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
MinJobAge=300
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
export SLURM_CONF="$dir/slurm.conf"
/usr/sbin/slurmctld -f "$dir/slurm.conf" -i
/usr/sbin/slurmd -f "$dir/slurm.conf"
for _ in $(seq 1 60); do
  if sinfo -h -o '%t' 2>/dev/null | grep -Eq '^(idle|mix|alloc)'; then
    echo "slurm: node $host up (SLURM_CONF=$dir/slurm.conf)" >&2
    exit 0
  fi
  sleep 1
done
echo "error: the slurm node did not come up within 60 s; see $dir/slurmctld.log and $dir/slurmd.log" >&2
sinfo >&2 || true
exit 1
