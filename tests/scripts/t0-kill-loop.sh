#!/usr/bin/env bash
# Runs a kill at t = 0 many times and counts the runs that stall (docs/faults.md,
# "Kills at t = 0"). Each run's stdout and stderr are piped (the race the loop hunts showed
# mostly then). A run that has not finished within LIMIT seconds is a stall: it gets SIGINT
# (the broker stops every node and cleans up) and is counted.
#
#   tests/scripts/t0-kill-loop.sh [-b MLCD] [-n RUNS] [-l LIMIT] [-m process|thread] [-H] [-- extra run flags]
#
# -H runs across two `mlcd host` daemons on 127.0.0.1 (placement by layer: leaders and core
# on host a, the layer-2 agents on b, so the bypassing followers 8 and 13 are remote and
# their applied answers come through the gateway); the script starts them and kills them
# when it ends.
#
# Each run, and each daemon, has a namespace directory of its own under a temporary directory,
# which the script reports if a run left anything in it.
#
# Prints one line per run (ok / stall / fail rc) and the counts; every ok run's
# agents/tracking/plan/alpha CSVs must be byte-identical to the first one (the kill is tick-exact), which
# the last line reports as `distinct outputs`.
set -u
bin=./target/release/mlcd
runs=40
limit=20
mode=process
hosts=
while [ $# -gt 0 ]; do
    case "$1" in
        -b) bin=$2; shift 2 ;;
        -n) runs=$2; shift 2 ;;
        -l) limit=$2; shift 2 ;;
        -m) mode=$2; shift 2 ;;
        -H) hosts=1; shift ;;
        --) shift; break ;;
        *) echo "usage: $0 [-b MLCD] [-n RUNS] [-l LIMIT] [-m process|thread] [-H] [-- extra run flags]" >&2; exit 2 ;;
    esac
done
scenario=$(dirname "$0")/../../scenarios/hex13.toml
work=$(mktemp -d /tmp/t0k.XXXXXX) # short: iceoryx2's socket paths live under it
ok=0 stall=0 fail=0
pids=()
keep=1
cleanup() {
    for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null; done
    for p in "${pids[@]}"; do wait "$p" 2>/dev/null; done
    [ "$keep" = 1 ] || rm -rf "$work"
}
trap cleanup EXIT
export MLCD_IPC_DIR=$work/ipc
mkdir -p "$MLCD_IPC_DIR"
if [ -n "$hosts" ]; then
    printf 'placement = "layer"\n' >"$work/hosts.toml"
    for h in a b; do
        port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
        mkdir -p "$work/ipc-$h"
        : >"$work/host-$h.out"
        MLCD_IPC_DIR=$work/ipc-$h "$bin" host --name "$h" --listen "tcp/127.0.0.1:$port" >"$work/host-$h.out" 2>&1 &
        pids+=($!)
        printf '[[hosts]]\nname = "%s"\nendpoint = "tcp/127.0.0.1:%s"\n' "$h" "$port" >>"$work/hosts.toml"
        for _ in $(seq 100); do grep -q "listening on" "$work/host-$h.out" && break; sleep 0.1; done
    done
    set -- --hosts "$work/hosts.toml" "$@"
fi
for i in $(seq 1 "$runs"); do
    out=$work/run$i
    timeout -s INT -k 10 "$limit" "$bin" run "$scenario" --kill 1@0 --policy bypass --mode "$mode" \
        --out "$out" "$@" 2>&1 | cat >"$work/log$i"
    rc=${PIPESTATUS[0]}
    if [ "$rc" = 0 ]; then
        ok=$((ok + 1))
        s=$(cat "$out"/{agents,tracking,plan,alpha}.csv | sha256sum | cut -c1-16)
        echo "$s" >>"$work/sums"
        echo "run $i: ok $s"
        rm -rf "$out" "$work/log$i"
    elif [ "$rc" = 124 ] || [ "$rc" = 130 ]; then
        stall=$((stall + 1))
        echo "run $i: stall (log $work/log$i)"
    else
        fail=$((fail + 1))
        echo "run $i: fail rc $rc (log $work/log$i)"
    fi
done
left=$(ls -A "$MLCD_IPC_DIR" | wc -l)
[ "$left" = 0 ] || echo "left in the namespace directory $MLCD_IPC_DIR: $left entries"
distinct=$(sort -u "$work/sums" 2>/dev/null | wc -l)
echo "runs $runs: ok $ok, stall $stall, fail $fail; distinct outputs $distinct"
if [ "$stall" = 0 ] && [ "$fail" = 0 ] && [ "$distinct" -le 1 ] && [ "$left" = 0 ]; then
    keep=0
else
    echo "logs kept in $work"
    exit 1
fi
