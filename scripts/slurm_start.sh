#!/usr/bin/env bash
# Starts a one-node SLURM cluster on localhost (munged + slurmctld + slurmd) for the scheduler
# tests: `bash scripts/slurm_start.sh DIR` writes DIR/slurm.conf, starts the daemons with their
# state, logs and pid files under DIR and waits until the node is idle. Then
# `export SLURM_CONF=DIR/slurm.conf` and use sbatch / sinfo; `bash scripts/slurm_stop.sh DIR` stops
# exactly these daemons (by their pid files). Needs root (slurmd runs jobs as their user) and
# installs Debian's slurm-wlm and munge when missing. Ports are picked free, and munged gets its own
# socket, so a second cluster (or a system munged) on the same machine does not collide.
set -euo pipefail
DIR=${1:?usage: slurm_start.sh DIR}
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)

if [ "$(id -u)" != 0 ]; then
  echo "slurm_start.sh: must run as root (slurmd starts jobs as their submitting user); found uid $(id -u)" >&2
  exit 1
fi
missing=""
for p in slurm-wlm munge; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  echo "apt-get install:$missing"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing
fi
for b in munged slurmctld slurmd sbatch sinfo; do
  command -v "$b" >/dev/null || [ -x "/usr/sbin/$b" ] || { echo "slurm_start.sh: $b not found after installing slurm-wlm and munge" >&2; exit 1; }
done
[ -f /etc/munge/munge.key ] || { echo "slurm_start.sh: /etc/munge/munge.key is missing (the munge package creates it)" >&2; exit 1; }

free_port() {
  local p
  for _ in $(seq 1 200); do
    p=$(( 20000 + RANDOM % 30000 ))
    if ! (exec 3<>/dev/tcp/127.0.0.1/$p) 2>/dev/null; then echo $p; return; fi
  done
  echo "slurm_start.sh: no free port found" >&2; exit 1
}
CTLD_PORT=$(free_port)
SLURMD_PORT=$(free_port)
while [ "$SLURMD_PORT" = "$CTLD_PORT" ]; do SLURMD_PORT=$(free_port); done

# munged: own socket, pid, log and seed files; it refuses directories others can write.
mkdir -p "$DIR/munge" "$DIR/state" "$DIR/spool" "$DIR/log"
chown munge:munge "$DIR/munge"
chmod 0755 "$DIR" "$DIR/munge"
SOCK="$DIR/munge/munge.socket"
runuser -u munge -- /usr/sbin/munged --socket="$SOCK" --pid-file="$DIR/munge/munged.pid" \
  --log-file="$DIR/munge/munged.log" --seed-file="$DIR/munge/munged.seed" --key-file=/etc/munge/munge.key
for _ in $(seq 1 50); do [ -S "$SOCK" ] && break; sleep 0.1; done
munge --socket="$SOCK" -n | unmunge --socket="$SOCK" >/dev/null || { echo "slurm_start.sh: munge does not work; see $DIR/munge/munged.log" >&2; exit 1; }

CPUS=$(nproc)
MEM=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 * 8 / 10 ))
cat > "$DIR/slurm.conf" <<CONF
ClusterName=fpvlocal
SlurmctldHost=localhost
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$SOCK
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool
SlurmctldPidFile=$DIR/slurmctld.pid
SlurmdPidFile=$DIR/slurmd.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
SchedulerType=sched/backfill
NodeName=localhost CPUs=$CPUS RealMemory=$MEM State=UNKNOWN
PartitionName=local Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF="$DIR/slurm.conf"
/usr/sbin/slurmctld -f "$SLURM_CONF"
/usr/sbin/slurmd -f "$SLURM_CONF"
for _ in $(seq 1 100); do
  state=$(sinfo -h -N -o %t 2>/dev/null | head -1 || true)
  if [ "$state" = "idle" ]; then
    echo "SLURM is up: export SLURM_CONF=$SLURM_CONF   (stop: bash scripts/slurm_stop.sh $DIR)"
    exit 0
  fi
  sleep 0.2
done
echo "slurm_start.sh: the node did not become idle in 20 s (state: ${state:-none}); logs in $DIR/log" >&2
tail -n 20 "$DIR/log/slurmctld.log" "$DIR/log/slurmd.log" >&2 || true
exit 1
