#!/usr/bin/env bash
# Stop the daemons of a cluster started by scripts/slurm/up.sh DIR, by PID, in reverse start order:
# SIGTERM, up to 3 s grace, then SIGKILL of the daemon's whole session (it was started by setsid,
# so its session id is its PID; this also ends job steps that slurmd left behind).
# Safe to call more than once and after a half-finished up.sh. Exit 0 when nothing is left running.
set -uo pipefail
DIR=${1:?usage: down.sh DIR}
[ -f "$DIR/pids" ] || exit 0
tac "$DIR/pids" | while read -r name pid; do
  [ -n "${pid:-}" ] || continue
  kill -0 "$pid" 2>/dev/null || continue
  kill -TERM "$pid" 2>/dev/null
  for _ in $(seq 15); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
  # the session of the daemon: its PID (setsid), e.g. runuser -> munged, slurmd -> slurmstepd
  pkill -KILL -s "$pid" 2>/dev/null
  kill -KILL "$pid" 2>/dev/null
  echo "slurm-down: stopped $name (pid $pid)" >&2
done
left=0
# /etc/slurm/slurm.conf, if it is the copy up.sh installed for this cluster
if [ -f /etc/slurm/slurm.conf ] && grep -qF "# nbv-test-cluster" /etc/slurm/slurm.conf \
   && grep -qF "everything under $DIR." /etc/slurm/slurm.conf; then
  rm -f /etc/slurm/slurm.conf
fi
alive() { kill -0 "$1" 2>/dev/null || pgrep -s "$1" >/dev/null 2>&1; }
while read -r name pid; do
  for _ in $(seq 25); do alive "$pid" || break; sleep 0.2; done   # SIGKILLed ones: a moment to go
  if alive "$pid"; then
    echo "slurm-down: $name (pid $pid) is still running" >&2; left=1
  fi
done < "$DIR/pids"
# the private munge folder (a link DIR/munge -> /tmp/nbv-munge.XXXXXX made by up.sh)
if [ -L "$DIR/munge" ]; then
  m=$(readlink "$DIR/munge")
  case "$m" in /tmp/nbv-munge.*) [ "$left" -eq 0 ] && rm -rf "$m" ;; esac
fi
exit $left
