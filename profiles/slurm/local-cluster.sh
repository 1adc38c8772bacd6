#!/usr/bin/env bash
# A real SLURM run on one machine (issue 17, item 4). Run as root, e.g. in a Debian 12 container:
#
#   profiles/slurm/local-cluster.sh                    # crossings smoke and smoke-chunked
#                                                      # (the same clip in 6 s chunks: chunk jobs)
#   profiles/slurm/local-cluster.sh smoke demo         # other crossings
#
# 1. installs Debian's slurm-wlm, slurmdbd, munge and mariadb-server (apt-get);
# 2. creates the munge key if missing and starts munged;
# 3. writes a single-node /etc/slurm/slurm.conf (this host, its CPUs and memory from
#    `slurmd -C`, partition `debug`, no cgroups) and slurmdbd.conf (job accounting in MariaDB:
#    Slurm 22.05 has no text-file accounting storage, and `sacct` as well as the executor
#    plugin's job-status query need it);
# 4. starts mariadb, slurmdbd, slurmctld and slurmd as plain daemons (no systemd) and waits
#    until the node is idle;
# 5. runs the DAG of the crossings through profiles/slurm/config.yaml (executor: slurm) with
#    the partition set to `debug` and no account (a copy of the profile under $CHECK_DIR; the
#    shipped profile stays the template for a real cluster);
# 6. prints sacct of that run;
# 7. runs the same crossings locally (snakemake --cores $CORES) and compares events.csv and
#    summary.json of each crossing byte for byte; exits 1 when any differs.
#
# Idempotent: packages, key, configuration and database are created only when missing or
# different, daemons started only when not running (restarted when their configuration
# changed). The two data roots $CHECK_DIR/slurm and $CHECK_DIR/local (WORKBENCH_DATA of the two
# runs) are emptied at every start, so both runs render and compute everything.
#
# Environment: CHECK_DIR (default /var/tmp/braking-slurm-check), VENV (default <repo>/.venv),
# CORES (local run, default 2).
set -euo pipefail

REPO=$(cd "$(dirname "$0")/../.." && pwd)
VENV=${VENV:-$REPO/.venv}
CHECK_DIR=${CHECK_DIR:-/var/tmp/braking-slurm-check}
CORES=${CORES:-2}
CROSSINGS=("$@")
[ ${#CROSSINGS[@]} -gt 0 ] || CROSSINGS=(smoke smoke-chunked)
CSV=$(IFS=,; echo "${CROSSINGS[*]}")
HOST=$(hostname -s)
CONF=/etc/slurm/slurm.conf
DBDCONF=/etc/slurm/slurmdbd.conf
CLUSTER=local
PARTITION=debug

say() { printf '\n==> %s\n' "$*"; }
die() { printf 'local-cluster.sh: %s\n' "$*" >&2; exit 1; }
running() { [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }
# stop_pidfile FILE: stop the daemon whose pid is in FILE (only that process), wait for it
stop_pidfile() {
    running "$1" || return 0
    local pid; pid=$(cat "$1"); kill "$pid"
    for _ in $(seq 60); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.5; done
    die "pid $pid ($1) did not stop"
}
# write_if_changed FILE MODE: stdin to FILE when different; status 0 when it was written
write_if_changed() {
    local tmp; tmp=$(mktemp)
    cat >"$tmp"
    if [ -f "$1" ] && cmp -s "$tmp" "$1"; then rm -f "$tmp"; return 1; fi
    install -m "$2" "$tmp" "$1"; rm -f "$tmp"; return 0
}

[ "$(id -u)" = 0 ] || die "run as root (it installs packages and starts daemons)"
[ -x "$VENV/bin/snakemake" ] || die "no $VENV/bin/snakemake: run 'make venv' first (or set VENV)"

# ---- 1. packages ----------------------------------------------------------------------------
PKGS=(slurm-wlm slurmdbd munge mariadb-server)
installed=$(dpkg-query -W -f='${db:Status-Status}\n' "${PKGS[@]}" 2>/dev/null | grep -cx installed || true)
if [ "$installed" = ${#PKGS[@]} ]; then
    say "packages already installed: ${PKGS[*]}"
else
    say "installing ${PKGS[*]}"
    apt-get update
    DEBIAN_FRONTEND=noninteractive apt-get install -y "${PKGS[@]}"
fi
slurmctld -V

# ---- 2. munge ---------------------------------------------------------------------------------
install -d -o munge -g munge -m 0700 /etc/munge /var/lib/munge /var/log/munge
install -d -o munge -g munge -m 0755 /run/munge
if [ ! -s /etc/munge/munge.key ]; then
    say "creating /etc/munge/munge.key"
    mungekey --create --keyfile=/etc/munge/munge.key
fi
chown munge:munge /etc/munge/munge.key; chmod 0400 /etc/munge/munge.key
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
    say "starting munged"
    runuser -u munge -- /usr/sbin/munged
    for _ in $(seq 20); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.5; done
fi
munge -n | unmunge >/dev/null || die "munge does not work (see /var/log/munge/munged.log)"

# ---- 3. configuration -------------------------------------------------------------------------
install -d -m 0755 /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/slurm
NODE=$(slurmd -C | head -n 1)          # NodeName=<host> CPUs=.. Boards=.. ... RealMemory=..
case "$NODE" in "NodeName=$HOST "*) ;; *) die "slurmd -C printed '$NODE', not NodeName=$HOST";; esac
slurm_changed=0
write_if_changed "$CONF" 0644 <<EOF && slurm_changed=1 || true
# Written by profiles/slurm/local-cluster.sh: one node (this host), no cgroups (containers).
ClusterName=$CLUSTER
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurm/slurmctld.pid
SlurmdPidFile=/run/slurm/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MinJobAge=600
JobAcctGatherType=jobacct_gather/linux
JobAcctGatherFrequency=30
AccountingStoreFlags=job_comment
AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=$HOST
JobCompType=jobcomp/filetxt
JobCompLoc=/var/log/slurm/jobcomp.log
$NODE State=UNKNOWN
PartitionName=$PARTITION Nodes=$HOST Default=YES MaxTime=INFINITE State=UP
EOF
dbd_changed=0
write_if_changed "$DBDCONF" 0600 <<EOF && dbd_changed=1 || true
# Written by profiles/slurm/local-cluster.sh: job accounting in the local MariaDB (socket auth).
AuthType=auth/munge
DbdHost=$HOST
SlurmUser=root
LogFile=/var/log/slurm/slurmdbd.log
PidFile=/run/slurm/slurmdbd.pid
StorageType=accounting_storage/mysql
StorageHost=localhost
StorageUser=root
StorageLoc=slurm_acct_db
EOF

# ---- 4. daemons -------------------------------------------------------------------------------
# MariaDB: Debian's root account authenticates by unix socket, so slurmdbd (root) needs no password.
if ! mysqladmin ping >/dev/null 2>&1; then
    say "starting mariadb"
    install -d -o mysql -g mysql -m 0755 /run/mysqld
    [ -d /var/lib/mysql/mysql ] || mariadb-install-db --user=mysql >/dev/null
    (setsid mysqld_safe >/var/log/slurm/mysqld_safe.log 2>&1 &)
    for _ in $(seq 60); do mysqladmin ping >/dev/null 2>&1 && break; sleep 1; done
    mysqladmin ping >/dev/null || die "mariadb did not start (see /var/log/mysql/error.log)"
fi
mysql -e "CREATE DATABASE IF NOT EXISTS slurm_acct_db"

if [ $dbd_changed = 1 ]; then stop_pidfile /run/slurm/slurmdbd.pid; fi
if ! running /run/slurm/slurmdbd.pid; then
    say "starting slurmdbd"
    slurmdbd
    for _ in $(seq 60); do sacctmgr -n list cluster >/dev/null 2>&1 && break; sleep 1; done
fi
sacctmgr -n list cluster >/dev/null || die "slurmdbd does not answer (see /var/log/slurm/slurmdbd.log)"
if ! sacctmgr -n -P list cluster format=cluster | grep -qx "$CLUSTER"; then
    sacctmgr -i add cluster "$CLUSTER"
fi

if [ $slurm_changed = 1 ]; then
    stop_pidfile /run/slurm/slurmd.pid; stop_pidfile /run/slurm/slurmctld.pid
fi
if ! running /run/slurm/slurmctld.pid; then say "starting slurmctld"; slurmctld; fi
if ! running /run/slurm/slurmd.pid; then say "starting slurmd"; slurmd; fi
say "waiting for node $HOST to be idle"
state=""
for _ in $(seq 60); do
    state=$(sinfo -h -n "$HOST" -o %T 2>/dev/null || true)
    case "$state" in
        idle|mixed|allocated) break;;
        down*|drain*) scontrol update nodename="$HOST" state=resume 2>/dev/null || true;;
    esac
    sleep 1
done
sinfo
case "$state" in idle|mixed|allocated) ;; *) die "node $HOST is '$state', not idle (see /var/log/slurm/)";; esac

# ---- 5. the DAG through the SLURM profile -----------------------------------------------------
case "$CHECK_DIR" in /?*) ;; *) die "CHECK_DIR must be an absolute path, not '$CHECK_DIR'";; esac
rm -rf "$CHECK_DIR/slurm" "$CHECK_DIR/local" "$CHECK_DIR/slurm-logs"
mkdir -p "$CHECK_DIR/slurm" "$CHECK_DIR/local" "$CHECK_DIR/profile"
cd "$REPO"
export PATH="$VENV/bin:$PATH" PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"
# The shipped profile with what differs on this one-node cluster: partition debug, no account,
# CPUs from each rule's threads (not 2 for every job), at most half the node's memory per job,
# the first status check after 10 s (not 40), job logs kept under $CHECK_DIR.
MEM=$(sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' <<<"$NODE")
"$VENV/bin/python" - "$REPO/profiles/slurm/config.yaml" "$CHECK_DIR/profile/config.yaml" \
        "$PARTITION" "$((MEM / 2))" "$CHECK_DIR/slurm-logs" <<'PY'
import sys
import yaml
src, dst, partition, mem_max, logdir = sys.argv[1:]
cfg = yaml.safe_load(open(src))
res = cfg.setdefault("default-resources", {})
res["slurm_partition"] = partition
res.pop("slurm_account", None)
res.pop("cpus_per_task", None)
res["mem_mb"] = min(int(res.get("mem_mb", mem_max)), int(mem_max))
cfg.update({"slurm-init-seconds-before-status-checks": 10, "slurm-logdir": logdir,
            "slurm-keep-successful-logs": True})
with open(dst, "w") as f:
    f.write(f"# generated by profiles/slurm/local-cluster.sh from {src}\n")
    yaml.safe_dump(cfg, f, sort_keys=False)
PY
say "SLURM run: crossings $CSV, WORKBENCH_DATA=$CHECK_DIR/slurm, profile $CHECK_DIR/profile"
cat "$CHECK_DIR/profile/config.yaml"
since=$(date +%Y-%m-%dT%H:%M:%S)
t0=$(date +%s)
WORKBENCH_DATA="$CHECK_DIR/slurm" "$VENV/bin/snakemake" --profile "$CHECK_DIR/profile" \
    --config crossings="$CSV"
t_slurm=$(( $(date +%s) - t0 ))

# ---- 6. sacct -------------------------------------------------------------------------------------
say "sacct (jobs since $since)"
sacct -X -S "$since" -o JobID,JobName%36,Comment%58,Partition,AllocCPUS,State,ExitCode,Elapsed
n_jobs=$(sacct -X -n -P -S "$since" -o State | wc -l)
n_done=$(sacct -X -n -P -S "$since" -o State | grep -cx COMPLETED || true)

# ---- 7. the same crossings locally, then compare ----------------------------------------------
say "local run: snakemake --cores $CORES, WORKBENCH_DATA=$CHECK_DIR/local"
t0=$(date +%s)
WORKBENCH_DATA="$CHECK_DIR/local" "$VENV/bin/snakemake" --profile profiles/local --cores "$CORES" \
    --config crossings="$CSV"
t_local=$(( $(date +%s) - t0 ))

say "comparing events.csv and summary.json (SLURM vs local)"
# Byte for byte; summary.json's provenance names its input events.csv by absolute path when the
# data folder is outside the repository, so there the two data roots are set equal first.
status=0
"$VENV/bin/python" - "$CHECK_DIR/slurm" "$CHECK_DIR/local" "${CROSSINGS[@]}" <<'PY' || status=1
import difflib, hashlib, os, sys
from lib import paths
roots, crossings, bad = sys.argv[1:3], sys.argv[3:], 0
for c in crossings:
    for name in ("events.csv", "summary.json"):
        data = []
        for r in roots:
            os.environ["WORKBENCH_DATA"] = r
            data.append(paths.processed_file(c, name).read_bytes())
        a, b = data
        tag = f"{c}/{name}  sha256 {hashlib.sha256(a).hexdigest()[:16]}  {len(a)} bytes"
        na, nb = (d.replace(r.encode(), b"$WORKBENCH_DATA") for d, r in zip(data, roots))
        if a == b:
            print(f"identical  {tag}")
        elif na == nb:
            print(f"identical  {c}/{name}  {len(a)} bytes, but for the data root in "
                  f"{a.count(roots[0].encode())} path(s)")
        else:
            bad = 1
            print(f"DIFFERENT  {c}/{name}")
            sys.stdout.writelines(difflib.unified_diff(
                na.decode(errors="replace").splitlines(True),
                nb.decode(errors="replace").splitlines(True), "slurm", "local", n=1))
sys.exit(bad)
PY
echo "SLURM jobs: $n_done of $n_jobs COMPLETED; wall time SLURM run ${t_slurm} s, local run ${t_local} s"
[ "$n_jobs" -gt 0 ] && [ "$n_done" = "$n_jobs" ] || { echo "not every SLURM job COMPLETED" >&2; status=1; }
exit $status
