#!/usr/bin/env bash
# A one-node Slurm cluster on this machine, for tests/test_slurm.py (Debian 12: slurm-wlm 22.05,
# munge, slurmdbd + MariaDB for accounting, which submitit needs to notice a cancelled job).
#
#   scripts/slurm_cluster.sh up       install what is missing, write the config, start the daemons,
#                                     wait until the node is idle and sacct answers (idempotent)
#   scripts/slurm_cluster.sh down     stop the daemons that `up` started (and nothing else)
#   scripts/slurm_cluster.sh status   say what runs; exit 0 when sinfo and sacct answer
#
# No systemd: munged (as the munge user), mariadbd, slurmdbd, slurmctld and slurmd run as plain
# daemons. The ones `up` started are listed in $QMAX_SLURM_STATE (default /run/qmax-slurm), with
# their pid files; `down` stops only those. Needs root and apt-get (for the first install).
# Config: /etc/slurm/slurm.conf and slurmdbd.conf, written only when absent or written by this
# script (a foreign slurm.conf is left alone and used as it is). One partition, `debug` (default);
# the node's CPUs and memory are `slurmd -C`'s; DefMemPerCPU=1024 so that a job takes only what it
# asks for; proctrack/linuxproc and task/none (no cgroups needed); JobRequeue=1.
set -euo pipefail

export PATH="$PATH:/usr/sbin:/sbin"  # the daemons live in sbin, which a user's PATH may lack
STATE=${QMAX_SLURM_STATE:-/run/qmax-slurm}
ETC=/etc/slurm
MARK="# Written by qmax scripts/slurm_cluster.sh"
CLUSTER=qmax
PARTITION=debug
DB=slurm_acct_db
DB_USER=slurm
DB_PASS=qmax-slurm-local  # a local-only account: MariaDB listens on its socket, not the network
WAIT_S=${QMAX_SLURM_WAIT_S:-60}

say() { echo "slurm_cluster: $*"; }
die() { echo "slurm_cluster: $*" >&2; exit 1; }

# -- daemons: pid files, liveness -----------------------------------------------------------------
pidfile_of() {
  case $1 in
    munged) echo /run/munge/munged.pid ;;
    mariadbd) echo /run/mysqld/mysqld.pid ;;
    *) echo "$STATE/$1.pid" ;;
  esac
}

# The pid of daemon $1 from its pid file, if that process is alive and is that program.
live_pid() {
  local f pid
  f=$(pidfile_of "$1")
  [[ -r $f ]] || return 1
  pid=$(tr -dc 0-9 <"$f")
  [[ -n $pid && -r /proc/$pid/comm ]] || return 1
  [[ $(cat "/proc/$pid/comm") == "$1" ]] || return 1
  echo "$pid"
}

started_by_us() { [[ -f $STATE/started ]] && grep -qx "$1" "$STATE/started"; }

record() { started_by_us "$1" || echo "$1" >>"$STATE/started"; }

# Start daemon $1 with the command "${@:2}" unless it runs already (ours or anyone's).
ensure() {
  local name=$1
  shift
  if pid=$(live_pid "$name"); then
    say "$name runs (pid $pid)"
    return 0
  fi
  if pgrep -x "$name" >/dev/null; then
    say "$name runs, not started by this script: left as it is"
    return 0
  fi
  "$@"
  local i
  for ((i = 0; i < WAIT_S * 10; i++)); do
    if pid=$(live_pid "$name"); then
      record "$name"
      say "$name started (pid $pid)"
      return 0
    fi
    sleep 0.1
  done
  die "$name did not start; see $STATE/*.log and /var/log/slurm/"
}

poll() {  # poll SECONDS COMMAND...: until COMMAND succeeds (status 0), else status 1
  local n=$1 i
  shift
  for ((i = 0; i < n * 2; i++)); do
    if declare -F "$1" >/dev/null; then  # a function here (it bounds its own commands)
      "$@" >/dev/null 2>&1 && return 0
    elif timeout 10 "$@" >/dev/null 2>&1; then
      return 0
    fi
    sleep 0.5
  done
  return 1
}

wait_for() {  # wait_for WHAT COMMAND...: until COMMAND succeeds, at most WAIT_S seconds
  local what=$1
  shift
  poll "$WAIT_S" "$@" || die "$what: no answer after ${WAIT_S}s (logs: $STATE/, /var/log/slurm/)"
}

# -- up -------------------------------------------------------------------------------------------
install_packages() {
  local need=()
  command -v slurmctld >/dev/null && command -v slurmd >/dev/null || need+=(slurm-wlm)
  command -v slurmdbd >/dev/null || need+=(slurmdbd)
  command -v munged >/dev/null || need+=(munge)
  command -v mariadbd >/dev/null || need+=(mariadb-server)
  ((${#need[@]} == 0)) && return 0
  command -v apt-get >/dev/null || die "missing ${need[*]} and no apt-get to install them"
  say "installing ${need[*]} (apt-get)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >"$STATE/apt.log" 2>&1 || die "apt-get update failed (see $STATE/apt.log)"
  apt-get install -y -q --no-install-recommends "${need[@]}" >>"$STATE/apt.log" 2>&1 ||
    die "apt-get install ${need[*]} failed (see $STATE/apt.log)"
}

# Write file $1 with the content of stdin (mode $2) if it differs; a file not written by this
# script is kept (returns 1).
write_conf() {
  local path=$1 mode=$2 new
  new=$(cat)
  if [[ -f $path ]] && ! head -1 "$path" | grep -qF "$MARK"; then
    say "$path was not written by this script: used as it is"
    return 1
  fi
  if [[ -f $path ]] && [[ $(cat "$path") == "$new" ]]; then return 0; fi
  printf '%s\n' "$new" >"$path"
  chmod "$mode" "$path"
  say "wrote $path"
}

write_configs() {
  local host node
  host=$(hostname -s)
  node=$(slurmd -C | head -1)  # NodeName=HOST CPUs=... RealMemory=...
  [[ $node == NodeName=* ]] || die "slurmd -C gave no node line: $node"
  mkdir -p "$ETC" /var/lib/slurm/slurmctld /var/lib/slurm/slurmd /var/log/slurm
  write_conf "$ETC/slurm.conf" 644 <<EOF || true
$MARK: a one-node cluster for the tests.
ClusterName=$CLUSTER
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=/var/lib/slurm/slurmctld
SlurmdSpoolDir=/var/lib/slurm/slurmd
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
MpiDefault=none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
DefMemPerCPU=1024
ReturnToService=2
JobRequeue=1
MinJobAge=300
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=$PARTITION Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
  write_conf "$ETC/slurmdbd.conf" 600 <<EOF || true
$MARK: accounting of the one-node test cluster.
AuthType=auth/munge
DbdHost=localhost
SlurmUser=root
PidFile=$STATE/slurmdbd.pid
LogFile=/var/log/slurm/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=localhost
StorageUser=$DB_USER
StoragePass=$DB_PASS
StorageLoc=$DB
EOF
}

start_munged() {
  install -d -o munge -g munge -m 0755 /run/munge
  [[ -s /etc/munge/munge.key ]] || { mungekey --create >/dev/null 2>&1 || die "no munge key"; }
  runuser -u munge -- /usr/sbin/munged
}

start_mariadbd() {
  install -d -o mysql -g mysql -m 0755 /run/mysqld
  [[ -d /var/lib/mysql/mysql ]] ||
    mariadb-install-db --user=mysql --datadir=/var/lib/mysql >"$STATE/mariadb-install.log" 2>&1
  setsid /usr/sbin/mariadbd --user=mysql --datadir=/var/lib/mysql \
    --socket=/run/mysqld/mysqld.sock --pid-file=/run/mysqld/mysqld.pid --skip-networking \
    </dev/null >>"$STATE/mariadbd.log" 2>&1 &
}

make_database() {
  mariadb -u root <<EOF
CREATE DATABASE IF NOT EXISTS $DB;
CREATE USER IF NOT EXISTS '$DB_USER'@'localhost' IDENTIFIED BY '$DB_PASS';
GRANT ALL ON $DB.* TO '$DB_USER'@'localhost';
EOF
}

node_ready() {  # the node answers and is usable (idle, or running jobs already)
  local s
  s=$(timeout 10 sinfo -h -N -p "$PARTITION" -o %T 2>/dev/null | head -1)
  [[ $s == idle || $s == mixed || $s == allocated ]]
}

up() {
  [[ $(id -u) == 0 ]] || die "needs root (installs packages, starts daemons as root)"
  mkdir -p "$STATE"
  install_packages
  write_configs
  ensure munged start_munged
  wait_for "munge" bash -c 'munge -n | unmunge'
  ensure mariadbd start_mariadbd
  wait_for "mariadb" mariadb -u root -e 'SELECT 1'
  make_database
  ensure slurmdbd slurmdbd
  wait_for "slurmdbd" sacctmgr -n list cluster
  if ! sacctmgr -n -P list cluster format=cluster | grep -qx "$CLUSTER"; then
    sacctmgr -i add cluster "$CLUSTER" >/dev/null
  fi
  ensure slurmctld slurmctld
  wait_for "slurmctld" scontrol ping
  ensure slurmd slurmd
  if ! poll "$((WAIT_S / 2))" node_ready; then  # e.g. down or drained after an unclean stop
    scontrol update nodename="$(hostname -s)" state=resume >/dev/null 2>&1 || true
    wait_for "node $(hostname -s) idle in partition $PARTITION" node_ready
  fi
  wait_for "sacct" sacct -n -X
  say "up: partition $PARTITION on $(hostname -s) ($(sinfo -h -p "$PARTITION" -o '%c CPUs, %m MB'))," \
    "accounting via slurmdbd"
}

# -- down, status ---------------------------------------------------------------------------------
down() {
  if [[ ! -f $STATE/started ]]; then
    say "down: nothing started by this script"
    return 0
  fi
  [[ $(id -u) == 0 ]] || die "needs root"
  local name pid i
  for name in slurmd slurmctld slurmdbd mariadbd munged; do  # the reverse of the start order
    started_by_us "$name" || continue
    if pid=$(live_pid "$name"); then
      kill -TERM "$pid"
      for ((i = 0; i < WAIT_S * 10; i++)); do
        [[ -d /proc/$pid ]] || break
        sleep 0.1
      done
      [[ -d /proc/$pid ]] && die "$name (pid $pid) did not stop"
      say "stopped $name (pid $pid)"
    fi
    sed -i "/^$name\$/d" "$STATE/started"
  done
  rm -f "$STATE/started"
  say "down"
}

status() {
  local name pid rc=0
  for name in munged mariadbd slurmdbd slurmctld slurmd; do
    if pid=$(live_pid "$name"); then
      say "$name: pid $pid$(started_by_us "$name" && echo ", started by this script")"
    elif pgrep -x "$name" >/dev/null; then
      say "$name: runs (not started by this script)"
    else
      say "$name: not running"
    fi
  done
  if node_ready; then say "sinfo: $(timeout 10 sinfo -h -N -o '%N %T')"; else say "sinfo: no usable node"; rc=1; fi
  if timeout 10 sacct -n -X >/dev/null 2>&1; then say "sacct: answers"; else say "sacct: no answer"; rc=1; fi
  return $rc
}

case ${1:-} in
  up) up ;;
  down) down ;;
  status) status ;;
  *) die "usage: $0 up|down|status" ;;
esac
