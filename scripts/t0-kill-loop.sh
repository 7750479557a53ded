#!/usr/bin/env bash
# Runs a kill at t = 0 many times and counts the runs that stall (docs/faults.md,
# "Kills at t = 0"). Each run's stdout and stderr are piped (the race the loop hunts showed
# mostly then). A run that has not finished within LIMIT seconds is a stall: it gets SIGINT
# (the broker stops every node and cleans up) and is counted.
#
#   scripts/t0-kill-loop.sh [-b MLCD] [-n RUNS] [-l LIMIT] [-m process|thread] [-- extra run flags]
#
# Prints one line per run (ok / stall / fail rc) and the counts; every ok run's
# agents/tracking/plan/alpha CSVs must be byte-identical to the first one (the kill is tick-exact), which
# the last line reports as `distinct outputs`.
set -u
bin=./target/release/mlcd
runs=40
limit=20
mode=process
while [ $# -gt 0 ]; do
    case "$1" in
        -b) bin=$2; shift 2 ;;
        -n) runs=$2; shift 2 ;;
        -l) limit=$2; shift 2 ;;
        -m) mode=$2; shift 2 ;;
        --) shift; break ;;
        *) echo "usage: $0 [-b MLCD] [-n RUNS] [-l LIMIT] [-m process|thread] [-- extra run flags]" >&2; exit 2 ;;
    esac
done
scenario=$(dirname "$0")/../scenarios/hex13.toml
work=$(mktemp -d /tmp/t0-kill-loop.XXXXXX)
ok=0 stall=0 fail=0
declare -A sums
for i in $(seq 1 "$runs"); do
    out=$work/run$i
    timeout -s INT -k 10 "$limit" "$bin" run "$scenario" --kill 1@0 --policy bypass --mode "$mode" \
        --out "$out" "$@" 2>&1 | cat >"$work/log$i"
    rc=${PIPESTATUS[0]}
    if [ "$rc" = 0 ]; then
        ok=$((ok + 1))
        s=$(cat "$out"/{agents,tracking,plan,alpha}.csv | sha256sum | cut -c1-16)
        sums[$s]=1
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
echo "runs $runs: ok $ok, stall $stall, fail $fail; distinct outputs ${#sums[@]}"
[ "$stall" = 0 ] && [ "$fail" = 0 ] && [ "${#sums[@]}" -le 1 ]
