#!/usr/bin/env bash
# Bring up a throw-away one-node SLURM cluster (Debian's slurm-wlm) on 127.0.0.1, for tests.
#
#   bash scripts/slurm/up.sh DIR      # DIR: an empty folder that holds everything of this cluster
#   source DIR/env                    # SLURM_CONF=DIR/slurm.conf for sbatch/squeue/srun/snakemake
#   bash scripts/slurm/down.sh DIR    # stop every daemon this script started, by PID
#
# Everything is private to DIR: slurm.conf, state, spool, logs, pid files, and a munged with its own
# socket; the ports are free ones picked at start-up; nothing is started by systemd. One thing is
# global: the job-step plugin drops SLURM_CONF before its nested `srun`, so srun inside a job reads
# /etc/slurm/slurm.conf: up.sh installs a copy there (marked, removed by down.sh) and refuses to
# touch one it did not write (a real cluster's: exit 77). Clusters on one machine therefore take
# turns: a lock holder (/tmp/nbv-slurm-cluster.lock, first line of DIR/pids) waits up to
# NBV_SLURM_LOCK_WAIT seconds (default 900) for another test cluster to go down.
# Started daemons are listed in DIR/pids (one "name pid" a line, in start order) as soon as each
# starts, so down.sh can stop them even when this script fails half-way.
#
# Exit status: 0 up; 77 cannot run here (not root, no apt-get, not Debian/Ubuntu: the reason is on
# stderr, the caller skips); anything else: a real failure (logs under DIR/log/).
# Needs root: installs `slurmctld slurmd slurm-client munge` (--no-install-recommends) when missing.
set -euo pipefail
DIR=${1:?usage: up.sh DIR}
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)
skip() { echo "slurm-up: cannot run here: $*" >&2; exit 77; }

# --- packages -------------------------------------------------------------------------------
PKGS="slurmctld slurmd slurm-client munge"
need_install=0
for b in slurmctld slurmd sbatch munged; do
  command -v "$b" >/dev/null 2>&1 || [ -x "/usr/sbin/$b" ] || need_install=1
done
[ "$(id -u)" -eq 0 ] || skip "not root (slurmd must run as root to launch jobs)"
if [ "$need_install" -eq 1 ]; then
  command -v apt-get >/dev/null 2>&1 || skip "no apt-get to install $PKGS (not Debian/Ubuntu)"
  export DEBIAN_FRONTEND=noninteractive
  echo "slurm-up: installing $PKGS" >&2
  # a lock: two test runs installing at once would fight over dpkg's lock
  (
    flock -w 600 9 || { echo "slurm-up: timed out waiting for /tmp/nbv-slurm-apt.lock" >&2; exit 1; }
    apt-get install -y -q --no-install-recommends $PKGS >"$DIR/apt.log" 2>&1 || {
      apt-get update -q >>"$DIR/apt.log" 2>&1 &&
      apt-get install -y -q --no-install-recommends $PKGS >>"$DIR/apt.log" 2>&1; } || {
      tail -20 "$DIR/apt.log" >&2; skip "apt-get install $PKGS failed (offline mirror?), see $DIR/apt.log"; }
  ) 9>/tmp/nbv-slurm-apt.lock
fi
PATH=$PATH:/usr/sbin:/sbin
ETC_CONF=/etc/slurm/slurm.conf
MARK="# nbv-test-cluster (scripts/slurm/up.sh)"
if [ -e "$ETC_CONF" ] && ! grep -qF "$MARK" "$ETC_CONF"; then
  skip "$ETC_CONF exists and was not written by scripts/slurm/up.sh (a real cluster?); not touching it"
fi

# --- layout ---------------------------------------------------------------------------------
mkdir -p "$DIR"/{state,spool,log,run}
: > "$DIR/pids"
# a failure from here on stops whatever was started (by PID, scripts/slurm/down.sh)
trap 'rc=$?; if [ $rc -ne 0 ]; then bash "$(dirname "$0")/down.sh" "$DIR" || true; fi; exit $rc' EXIT
# munged (user munge) must reach its socket folder: DIR may sit under a private (0700) temp folder,
# so its files live in a folder of their own under /tmp, linked as DIR/munge (removed by down.sh)
MUNGE_DIR=$(mktemp -d /tmp/nbv-munge.XXXXXX)
chown munge:munge "$MUNGE_DIR"
chmod 0755 "$MUNGE_DIR"   # munged wants execute permission for all on its socket folder
ln -sfn "$MUNGE_DIR" "$DIR/munge"
start() {  # start NAME CMD...: in its own session, logging to DIR/log/NAME.out; record the PID
  local name=$1; shift
  setsid "$@" >"$DIR/log/$name.out" 2>&1 < /dev/null &
  echo "$name $!" >> "$DIR/pids"
}
wait_for() {  # wait_for SECONDS WHAT CMD...
  local t=$1 what=$2; shift 2
  for _ in $(seq $((t * 5))); do "$@" >/dev/null 2>&1 && return 0; sleep 0.2; done
  echo "slurm-up: $what did not come up in ${t}s; logs in $DIR/log:" >&2
  tail -n 20 "$DIR"/log/* >&2 || true
  return 1
}

# one test cluster at a time on this machine (see above): hold the lock until down.sh
LOCK_WAIT=${NBV_SLURM_LOCK_WAIT:-900}
start lock flock -w "$LOCK_WAIT" /tmp/nbv-slurm-cluster.lock sh -c "touch '$DIR/run/locked'; exec sleep 86400"
wait_for "$LOCK_WAIT" "the cluster lock /tmp/nbv-slurm-cluster.lock (another test cluster is up)" \
  test -e "$DIR/run/locked"
if [ -e "$ETC_CONF" ] && ! grep -qF "$MARK" "$ETC_CONF"; then
  skip "$ETC_CONF appeared and was not written by scripts/slurm/up.sh; not touching it"
fi

HOST=$(hostname -s)
CPUS=$(nproc)
MEM=$(awk '/MemTotal/ {print int($2 / 1024 * 0.85)}' /proc/meminfo)
read -r CTLD_PORT SLURMD_PORT < <(python3 - <<'PY'
import socket
socks = [socket.socket() for _ in range(2)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*[s.getsockname()[1] for s in socks])
PY
)
MUNGE_SOCK="$MUNGE_DIR/munge.socket"

cat > "$DIR/slurm.conf" <<CONF
$MARK
# A one-node test cluster, everything under $DIR.
ClusterName=nbvtest
SlurmctldHost=$HOST(127.0.0.1)
SlurmctldPort=$CTLD_PORT
SlurmdPort=$SLURMD_PORT
SlurmUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$MUNGE_SOCK
StateSaveLocation=$DIR/state
SlurmdSpoolDir=$DIR/spool/slurmd-%n
SlurmctldPidFile=$DIR/run/slurmctld.pid
SlurmdPidFile=$DIR/run/slurmd-%n.pid
SlurmctldLogFile=$DIR/log/slurmctld.log
SlurmdLogFile=$DIR/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
MpiDefault=none
MailProg=/bin/true
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
ReturnToService=2
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
# without a default, a job with no memory request takes the whole node
DefMemPerCPU=1000
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MinJobAge=300
InactiveLimit=0
KillWait=5
SlurmdTimeout=60
NodeName=$HOST NodeAddr=127.0.0.1 CPUs=$CPUS RealMemory=$MEM State=UNKNOWN
PartitionName=main Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
CONF
mkdir -p /etc/slurm
cp "$DIR/slurm.conf" "$ETC_CONF.nbv-tmp" && mv "$ETC_CONF.nbv-tmp" "$ETC_CONF"
printf 'export SLURM_CONF=%q\n' "$DIR/slurm.conf" > "$DIR/env"
export SLURM_CONF="$DIR/slurm.conf"


start munged runuser -u munge -- munged -F --socket="$MUNGE_SOCK" --pid-file="$MUNGE_DIR/munged.pid" \
  --seed-file="$MUNGE_DIR/munged.seed" --log-file="$MUNGE_DIR/munged.log" --key-file=/etc/munge/munge.key
wait_for 10 munged sh -c "munge -S '$MUNGE_SOCK' -n | unmunge -S '$MUNGE_SOCK'"
start slurmctld slurmctld -D -i -f "$DIR/slurm.conf"
wait_for 30 slurmctld scontrol ping
start slurmd slurmd -D -f "$DIR/slurm.conf"
# the node must be idle (not down/drained) before jobs can run on it
wait_for 40 "slurmd (node $HOST idle)" sh -c "sinfo -h -N -o '%T' | grep -qx idle"
echo "slurm-up: one-node cluster up in $DIR (node $HOST, $CPUS CPUs, ${MEM} MB, ports $CTLD_PORT/$SLURMD_PORT)" >&2
