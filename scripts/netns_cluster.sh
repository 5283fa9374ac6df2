#!/usr/bin/env bash
# A multi-node test bed on one machine: three "nodes" as Linux network namespaces (each with its
# own address on a private bridge and its own host name), and on them an MLflow server, a Slurm
# cluster and a Ray cluster (Debian 12 packages: slurm-wlm 22.05, slurmdbd, munge, mariadb-server;
# the project's .venv for MLflow and Ray). Nothing leaves the machine: the bridge has no route out.
#
#   scripts/netns_cluster.sh up       make the nodes, start the daemons, wait until they answer
#   scripts/netns_cluster.sh down     stop what `up` started, remove the namespaces and the bridge
#   scripts/netns_cluster.sh status   say what runs; exit 0 when every service answers
#   scripts/netns_cluster.sh env      the variables a client on this machine needs (eval it)
#   scripts/netns_cluster.sh exec NODE CMD...   run CMD on a node (its namespace and host name)
#   scripts/netns_cluster.sh lose NODE  SIGKILL everything on a worker node (its daemons and jobs),
#                                       as a node that loses power; `up` brings it back
#
# Nodes (names and addresses are this script's own; the one-node cluster of slurm_cluster.sh and
# anything else on the machine is not touched, since every daemon here lives in its own network
# namespace, with its own config, munge socket, MariaDB, state and log folders):
#   qmxc-head 10.231.7.10  MLflow server (:5000, basic auth), slurmctld, slurmdbd + MariaDB, Ray head (:6379)
#   qmxc-n1   10.231.7.11  slurmd, Ray worker
#   qmxc-n2   10.231.7.12  slurmd
# The bridge qmxc-br0 is 10.231.7.1 on the machine itself, so that a client here reaches them.
# The filesystem is shared by all nodes, as on a cluster with a shared home.
# State: $QMAX_NETNS_STATE (default /run/qmax-netns): configs, sockets, pid files, logs, and the
# list of what `up` made (`down` undoes only that). Data: $QMAX_NETNS_DATA (/var/lib/qmax-netns).
set -euo pipefail

export PATH="$PATH:/usr/sbin:/sbin"
ROOT=$(cd "$(dirname "$0")/.." && pwd)
VENV=${QMAX_VENV:-$ROOT/.venv}
STATE=${QMAX_NETNS_STATE:-/run/qmax-netns}
DATA=${QMAX_NETNS_DATA:-/var/lib/qmax-netns}
WAIT_S=${QMAX_NETNS_WAIT_S:-120}
BRIDGE=qmxc-br0
NET=10.231.7
NODES=(qmxc-head qmxc-n1 qmxc-n2)
declare -A ADDR=([qmxc-head]=$NET.10 [qmxc-n1]=$NET.11 [qmxc-n2]=$NET.12)
HEAD=qmxc-head
SLURM_NODES=(qmxc-n1 qmxc-n2)
RAY_WORKERS=(qmxc-n1)
CLUSTER=qmxc
PARTITION=nodes
MLFLOW_PORT=5000
RAY_PORT=6379
DB_PASS=qmax-netns-local  # MariaDB listens on the head's private address only

say() { echo "netns_cluster: $*"; }
die() { echo "netns_cluster: $*" >&2; exit 1; }

made() { [[ -f $STATE/made ]] && grep -qx "$1" "$STATE/made"; }
record() { made "$1" || echo "$1" >>"$STATE/made"; }

# On a node: its network namespace (nsenter: unlike `ip netns exec` it keeps the machine's /sys,
# whose cgroup folders slurmd needs), its own host name (a UTS namespace) and a private mount
# namespace in which /run/munge is this test bed's munge folder (so that Slurm's daemons and
# commands there use our munged, and any munged of the machine is left alone).
NODE_SH='hostname "$0"; mkdir -p /run/munge; mount --bind "$QMAX_NETNS_MUNGE" /run/munge; exec "$@"'
on() {  # on NODE CMD...: run CMD on NODE
  local node=$1
  shift
  QMAX_NETNS_MUNGE=$STATE/munge nsenter --net=/run/netns/"$node" unshare --uts --mount -- sh -c "$NODE_SH" "$node" "$@"
}

alive() {  # alive NAME: the pid in $STATE/NAME.pid is a live process
  local f=$STATE/$1.pid pid
  [[ -r $f ]] || return 1
  pid=$(tr -dc 0-9 <"$f")
  [[ -n $pid && -d /proc/$pid ]] || return 1
  echo "$pid"
}

poll() {  # poll SECONDS CMD...: until CMD succeeds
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

wait_for() { local what=$1; shift; poll "$WAIT_S" "$@" || die "$what: no answer after ${WAIT_S}s (logs: $STATE/)"; }

# -- the network ----------------------------------------------------------------------------------
net_up() {
  if ! ip link show "$BRIDGE" >/dev/null 2>&1; then
    ip link add "$BRIDGE" type bridge
    ip addr add "$NET.1/24" dev "$BRIDGE"
    record "link $BRIDGE"
  fi
  ip link set "$BRIDGE" up
  local node
  for node in "${NODES[@]}"; do
    if ! ip netns list | grep -qw "^$node"; then
      ip netns add "$node"
      record "netns $node"
    fi
    if ! ip -n "$node" link show eth0 >/dev/null 2>&1; then
      ip link add "v-$node" type veth peer name eth0 netns "$node"
      ip link set "v-$node" master "$BRIDGE" up
      ip -n "$node" addr add "${ADDR[$node]}/24" dev eth0
      ip -n "$node" link set eth0 up
      ip -n "$node" link set lo up
    fi
  done
}

# -- the daemons ----------------------------------------------------------------------------------
start() {  # start NAME NODE CMD...: unless it runs, start CMD on NODE in the background
  local name=$1 node=$2
  shift 2
  if pid=$(alive "$name"); then say "$name runs (pid $pid)"; return 0; fi
  QMAX_NETNS_MUNGE=$STATE/munge setsid nsenter --net=/run/netns/"$node" unshare --uts --mount -- \
    sh -c "$NODE_SH" "$node" "$@" </dev/null >>"$STATE/$name.log" 2>&1 &
  echo $! >"$STATE/$name.pid"
  record "daemon $name"
  say "$name started on $node (pid $!)"
}

write_configs() {
  mkdir -p "$STATE/etc" "$STATE/munge" "$DATA/slurmctld" "$DATA/mysql"
  local node cpus mem
  read -r cpus mem < <(slurmd -C | head -1 | sed -E 's/.*CPUs=([0-9]+).*RealMemory=([0-9]+).*/\1 \2/')
  cat >"$STATE/etc/slurm.conf" <<EOF
# Written by qmax scripts/netns_cluster.sh: the multi-node test bed.
ClusterName=$CLUSTER
SlurmctldHost=$HEAD(${ADDR[$HEAD]})
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$DATA/slurmctld
SlurmdSpoolDir=$DATA/slurmd-%n
SlurmctldPidFile=$STATE/slurmctld.pidfile
SlurmdPidFile=$STATE/slurmd-%n.pidfile
SlurmctldLogFile=$STATE/slurmctld.daemon.log
SlurmdLogFile=$STATE/slurmd-%n.daemon.log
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
SlurmdTimeout=20
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=${ADDR[$HEAD]}
EOF
  for node in "${SLURM_NODES[@]}"; do
    echo "NodeName=$node NodeAddr=${ADDR[$node]} CPUs=$cpus RealMemory=$((mem / ${#SLURM_NODES[@]})) State=UNKNOWN" >>"$STATE/etc/slurm.conf"
  done
  echo "PartitionName=$PARTITION Nodes=$(IFS=,; echo "${SLURM_NODES[*]}") Default=YES MaxTime=INFINITE State=UP" >>"$STATE/etc/slurm.conf"
  cat >"$STATE/etc/slurmdbd.conf" <<EOF
# Written by qmax scripts/netns_cluster.sh: accounting of the test bed.
AuthType=auth/munge
DbdHost=$HEAD
DbdAddr=${ADDR[$HEAD]}
SlurmUser=root
PidFile=$STATE/slurmdbd.pidfile
LogFile=$STATE/slurmdbd.daemon.log
StorageType=accounting_storage/mysql
StorageHost=${ADDR[$HEAD]}
StorageUser=slurm
StoragePass=$DB_PASS
StorageLoc=qmxc_acct_db
EOF
  chmod 600 "$STATE/etc/slurmdbd.conf"
  mkdir -p "$DATA"/slurmd-{qmxc-n1,qmxc-n2}
}

munge_up() {
  chown munge:munge "$STATE/munge"
  chmod 755 "$STATE/munge"  # munged wants the socket's folder reachable by every client
  if [[ ! -s $STATE/munge/munge.key ]]; then
    dd if=/dev/urandom of="$STATE/munge/munge.key" bs=1024 count=1 status=none
    chown munge:munge "$STATE/munge/munge.key"
    chmod 400 "$STATE/munge/munge.key"
  fi
  if ! alive munged >/dev/null; then
    runuser -u munge -- munged --socket="$STATE/munge/munge.socket.2" \
      --key-file="$STATE/munge/munge.key" --pid-file="$STATE/munge/munged.pid" \
      --log-file="$STATE/munge/munged.log" --seed-file="$STATE/munge/munged.seed"
    poll 20 test -s "$STATE/munge/munged.pid" || die "munged did not start ($STATE/munge/munged.log)"
    cp "$STATE/munge/munged.pid" "$STATE/munged.pid"
    record "daemon munged"
    say "munged started (socket $STATE/munge/munge.socket.2, seen as /run/munge on the nodes)"
  fi
}

mariadb_up() {
  chown -R mysql:mysql "$DATA/mysql"
  install -d -o mysql -g mysql -m 0755 "$STATE/mysql"
  [[ -d $DATA/mysql/mysql ]] ||
    mariadb-install-db --user=mysql --datadir="$DATA/mysql" >"$STATE/mariadb-install.log" 2>&1
  start mariadbd "$HEAD" /usr/sbin/mariadbd --user=mysql --datadir="$DATA/mysql" \
    --socket="$STATE/mysql/mysqld.sock" --pid-file="$STATE/mysql/mysqld.pid" --port=3306 \
    --bind-address="${ADDR[$HEAD]}" --skip-name-resolve
  wait_for mariadb mariadb --socket="$STATE/mysql/mysqld.sock" -u root -e 'SELECT 1'
  mariadb --socket="$STATE/mysql/mysqld.sock" -u root <<EOF
CREATE DATABASE IF NOT EXISTS qmxc_acct_db;
CREATE USER IF NOT EXISTS 'slurm'@'${ADDR[$HEAD]}' IDENTIFIED BY '$DB_PASS';
GRANT ALL ON qmxc_acct_db.* TO 'slurm'@'${ADDR[$HEAD]}';
EOF
}

slurm_cmd() { SLURM_CONF=$STATE/etc/slurm.conf on "$HEAD" "$@"; }  # a Slurm command, on the head

node_states() { slurm_cmd timeout 10 sinfo -h -N -p "$PARTITION" -o '%N %T' 2>/dev/null; }

nodes_ready() {  # every slurmd node usable
  local s
  s=$(node_states) || return 1
  [[ $(grep -cE ' (idle|mixed|allocated)$' <<<"$s") == "${#SLURM_NODES[@]}" ]]
}

slurm_up() {
  export SLURM_CONF=$STATE/etc/slurm.conf
  start slurmdbd "$HEAD" /usr/sbin/slurmdbd -D
  wait_for slurmdbd slurm_cmd timeout 10 sacctmgr -n list cluster
  local clusters
  clusters=$(slurm_cmd sacctmgr -n -P list cluster format=cluster)
  grep -qx "$CLUSTER" <<<"$clusters" || slurm_cmd sacctmgr -i add cluster "$CLUSTER" >/dev/null
  start slurmctld "$HEAD" /usr/sbin/slurmctld -D
  wait_for slurmctld slurm_cmd timeout 10 scontrol ping
  local node
  for node in "${SLURM_NODES[@]}"; do
    start "slurmd-$node" "$node" /usr/sbin/slurmd -D -N "$node"
  done
  if ! poll 30 nodes_ready; then
    for node in "${SLURM_NODES[@]}"; do
      slurm_cmd scontrol update nodename="$node" state=resume >/dev/null 2>&1 || true
    done
    wait_for "slurmd on ${SLURM_NODES[*]}" nodes_ready
  fi
  wait_for sacct slurm_cmd timeout 10 sacct -n -X
}

# The server runs MLflow's basic-auth app. Its secrets live in $DATA/mlflow/secrets (root only;
# they outlive `down`, as the user database does): the admin's password, read by the server from
# its environment (MLFLOW_AUTH_ADMIN_*; the auth config file holds none), and the password of the
# user `qmax` that clients log in as (`env` prints it as MLFLOW_TRACKING_USERNAME/PASSWORD).
MLFLOW_ADMIN=admin
MLFLOW_USER=qmax

secret() {  # secret NAME: the secret's value, made on first use
  local dir=$DATA/mlflow/secrets
  install -d -m 0700 "$dir"
  [[ -s $dir/$1 ]] || (umask 077; head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$dir/$1")
  cat "$dir/$1"
}

mlflow_api() {  # mlflow_api LOGIN PASSWORD PATH [JSON]: a request as LOGIN (no secret in argv)
  local url="http://${ADDR[$HEAD]}:$MLFLOW_PORT$3"
  if [[ -n ${4:-} ]]; then
    curl -sf -K - -X POST -H 'Content-Type: application/json' -d @/dev/fd/3 "$url" \
      <<<"user = \"$1:$2\"" 3<<<"$4"
  else
    curl -sf -K - "$url" <<<"user = \"$1:$2\""
  fi
}

mlflow_login_ok() {
  [[ -s $DATA/mlflow/secrets/user_password ]] || return 1
  mlflow_api "$MLFLOW_USER" "$(secret user_password)" "/api/2.0/mlflow/users/get?username=$MLFLOW_USER" >/dev/null
}

mlflow_up() {
  mkdir -p "$DATA/mlflow"
  cat >"$STATE/basic_auth.ini" <<EOF
[mlflow]
default_permission = NO_PERMISSIONS
database_uri = sqlite:///$DATA/mlflow/basic_auth.db
authorization_function = mlflow.server.auth:authenticate_request_basic_auth
# a login checked once a minute per worker, not on every request (its password hash costs ~0.1-0.5 s
# of CPU on a loaded machine; a sweep makes several requests per iteration)
auth_cache_ttl_seconds = 60
EOF
  (  # the secrets reach the server through its environment only (exported in this subshell)
    MLFLOW_AUTH_ADMIN_PASSWORD=$(secret admin_password)
    MLFLOW_FLASK_SERVER_SECRET_KEY=$(secret flask_key)
    export MLFLOW_AUTH_CONFIG_PATH=$STATE/basic_auth.ini MLFLOW_AUTH_ADMIN_USERNAME=$MLFLOW_ADMIN \
      MLFLOW_AUTH_ADMIN_PASSWORD MLFLOW_FLASK_SERVER_SECRET_KEY
    start mlflow "$HEAD" env -u MLFLOW_TRACKING_URI "$VENV/bin/mlflow" server --app-name basic-auth \
      --backend-store-uri "sqlite:///$DATA/mlflow/mlflow.db" \
      --artifacts-destination "$DATA/mlflow/mlartifacts" --host "${ADDR[$HEAD]}" \
      --port "$MLFLOW_PORT" --workers 2 --allowed-hosts "${ADDR[$HEAD]}:$MLFLOW_PORT,$HEAD:$MLFLOW_PORT"
  )
  wait_for "mlflow server" curl -sf "http://${ADDR[$HEAD]}:$MLFLOW_PORT/health"
  if ! mlflow_login_ok; then  # the first start: the admin makes the clients' user
    mlflow_api "$MLFLOW_ADMIN" "$(secret admin_password)" /api/2.0/mlflow/users/create \
      "{\"username\": \"$MLFLOW_USER\", \"password\": \"$(secret user_password)\"}" >/dev/null ||
      die "mlflow: cannot make user $MLFLOW_USER as $MLFLOW_ADMIN ($STATE/mlflow.log)"
    wait_for "mlflow login of $MLFLOW_USER" mlflow_login_ok
  fi
}

# the clients' login (`env`; also the Ray nodes' environment: Ray's workers run tasks with the
# environment of their node's `ray start`, not the launching shell's)
mlflow_env() { echo "MLFLOW_TRACKING_USERNAME=$MLFLOW_USER MLFLOW_TRACKING_PASSWORD=$(secret user_password)"; }

ray_env() {
  [[ -s $STATE/ray_token ]] || { head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$STATE/ray_token"; }
  chmod 600 "$STATE/ray_token"
  echo "RAY_AUTH_TOKEN=$(cat "$STATE/ray_token")" "RAY_USAGE_STATS_ENABLED=0"
}

ray_up() {
  local node tmp
  # `ray start --block` keeps the node in the foreground: its pid is the node's life
  tmp=$STATE/ray-$HEAD
  mkdir -p "$tmp"
  export $(mlflow_env)  # Ray's workers run tasks in the environment of their node's `ray start`
  start "ray-$HEAD" "$HEAD" env $(ray_env) "$VENV/bin/ray" start --head --block \
    --node-ip-address="${ADDR[$HEAD]}" --port="$RAY_PORT" --num-cpus=1 --temp-dir="$tmp" \
    --include-dashboard=false --disable-usage-stats
  for node in "${RAY_WORKERS[@]}"; do
    tmp=$STATE/ray-$node
    mkdir -p "$tmp"
    poll 60 ip netns exec "$HEAD" bash -c "echo >/dev/tcp/${ADDR[$HEAD]}/$RAY_PORT" ||
      die "ray head: no answer on ${ADDR[$HEAD]}:$RAY_PORT"
    start "ray-$node" "$node" env $(ray_env) "$VENV/bin/ray" start --block \
      --address="${ADDR[$HEAD]}:$RAY_PORT" --node-ip-address="${ADDR[$node]}" --num-cpus=2 \
      --temp-dir="$tmp" --disable-usage-stats
  done
}

up() {
  [[ $(id -u) == 0 ]] || die "needs root (namespaces, a bridge, daemons)"
  ip netns list >/dev/null 2>&1 || die "no network namespaces here (ip netns)"
  for cmd in slurmctld slurmd slurmdbd munged mariadbd; do
    command -v $cmd >/dev/null || die "missing $cmd: apt-get install slurm-wlm slurmdbd munge mariadb-server"
  done
  [[ -x $VENV/bin/mlflow && -x $VENV/bin/ray ]] || die "no mlflow/ray in $VENV (make test, or QMAX_VENV=...)"
  mkdir -p "$STATE" "$DATA"
  net_up
  write_configs
  munge_up
  mariadb_up
  slurm_up
  mlflow_up
  ray_up
  say "up: $(node_states | tr '\n' ' ')| mlflow http://${ADDR[$HEAD]}:$MLFLOW_PORT | ray ${ADDR[$HEAD]}:$RAY_PORT"
}

stop_pid() {  # stop_pid NAME: SIGTERM the process group of NAME, SIGKILL what is left after 20 s
  local pid i
  pid=$(alive "$1") || return 0
  kill -TERM -- "-$pid" 2>/dev/null || kill -TERM "$pid" 2>/dev/null || true
  for ((i = 0; i < 200; i++)); do [[ -d /proc/$pid ]] || break; sleep 0.1; done
  [[ -d /proc/$pid ]] && { kill -KILL -- "-$pid" 2>/dev/null || kill -KILL "$pid" 2>/dev/null || true; }
  say "stopped $1 (pid $pid)"
}

down() {
  [[ -f $STATE/made ]] || { say "down: nothing made by this script"; return 0; }
  [[ $(id -u) == 0 ]] || die "needs root"
  local item node
  for item in ray-qmxc-n1 ray-qmxc-head mlflow slurmd-qmxc-n2 slurmd-qmxc-n1 slurmctld slurmdbd mariadbd; do
    made "daemon $item" && stop_pid "$item"
  done
  if made "daemon munged" && pid=$(alive munged); then kill -TERM "$pid"; say "stopped munged (pid $pid)"; fi
  for node in "${NODES[@]}"; do
    if made "netns $node"; then
      # whatever still runs in the namespace was started there by this script
      for pid in $(ip netns pids "$node" 2>/dev/null); do kill -KILL "$pid" 2>/dev/null || true; done
      ip netns del "$node"
      say "removed namespace $node"
    fi
  done
  if made "link $BRIDGE"; then ip link del "$BRIDGE" 2>/dev/null || true; say "removed $BRIDGE"; fi
  rm -f "$STATE/made"
  say "down"
}

status() {
  local rc=0 name pid
  for name in munged mariadbd slurmdbd slurmctld slurmd-qmxc-n1 slurmd-qmxc-n2 mlflow ray-qmxc-head ray-qmxc-n1; do
    if pid=$(alive "$name"); then say "$name: pid $pid"; else say "$name: not running"; rc=1; fi
  done
  if nodes_ready; then say "sinfo: $(node_states | tr '\n' ' ')"; else say "sinfo: not every node is usable"; rc=1; fi
  curl -sf "http://${ADDR[$HEAD]}:$MLFLOW_PORT/health" >/dev/null && say "mlflow: answers" || { say "mlflow: no answer"; rc=1; }
  mlflow_login_ok && say "mlflow: user $MLFLOW_USER logs in" || { say "mlflow: no login for $MLFLOW_USER"; rc=1; }
  return $rc
}

lose() {  # lose NODE: the node goes away as if its power failed (`up` brings it back)
  local node=${1:-} pids
  [[ " ${NODES[*]} " == *" $node "* && $node != "$HEAD" ]] || die "lose: not a worker node: '$node'"
  [[ $(id -u) == 0 ]] || die "needs root"
  pids=$(ip netns pids "$node" 2>/dev/null | tr '\n' ' ')
  [[ -n $pids ]] || { say "lose $node: nothing runs there"; return 0; }
  kill -KILL $pids 2>/dev/null || true
  say "lost $node: SIGKILL to its $(wc -w <<<"$pids") processes (daemons and jobs)"
}

case ${1:-} in
  up) up ;;
  down) down ;;
  status) status ;;
  env)
    echo "export SLURM_CONF=$STATE/etc/slurm.conf MLFLOW_TRACKING_URI=http://${ADDR[$HEAD]}:$MLFLOW_PORT"
    echo "export $(mlflow_env)"
    echo "export $(ray_env) RAY_ADDRESS=${ADDR[$HEAD]}:$RAY_PORT QMAX_NETNS_PARTITION=$PARTITION"
    ;;
  exec) shift; node=$1; shift; on "$node" "$@" ;;
  lose) shift; lose "$@" ;;
  *) die "usage: $0 up|down|status|env|exec NODE CMD...|lose NODE" ;;
esac
