#!/usr/bin/env bash
# The suite under load (issue 7): copy A runs the whole suite five times while copy B runs it over and
# over beside it. Usage: bench/suite_under_load.sh CLONE_A CLONE_B [RUNS]   (two clones of this repo)
# Results: one line per run in $OUT (default /tmp/uavq-load-results.txt); logs beside it.
# The SITL variables are taken from the environment, or from ../shared/sitl as .ci/run does.
set -u
a=$(cd "$1" && pwd); b=$(cd "$2" && pwd); runs=${3:-5}
out=${OUT:-/tmp/uavq-load-results.txt}; logs=$(dirname "$out")
sitl="$(cd "$(dirname "$0")/../.." && pwd)/shared/sitl"
export UAVQ_ARDUCOPTER_SITL=${UAVQ_ARDUCOPTER_SITL:-$sitl/arducopter} UAVQ_ARDUCOPTER_PARM=${UAVQ_ARDUCOPTER_PARM:-$sitl/copter.parm}
export UAVQ_PX4_SITL=${UAVQ_PX4_SITL:-$sitl/px4-sitl.tar.gz} CI=true
done_flag=$(mktemp -u); : > "$out"
( cd "$b"; i=0; while [ ! -e "$done_flag" ]; do i=$((i+1)); s=$(date +%s); make test > "$logs/load-B-$i.log" 2>&1
    echo "B run $i rc=$? $(( $(date +%s) - s )) s $(grep -E 'passed|failed' "$logs/load-B-$i.log" | tail -n 1)" >> "$out"; done ) &
cd "$a"
for i in $(seq 1 "$runs"); do
  s=$(date +%s); make test > "$logs/load-A-$i.log" 2>&1
  echo "A run $i rc=$? $(( $(date +%s) - s )) s $(grep -E 'passed|failed' "$logs/load-A-$i.log" | tail -n 1)" >> "$out"
done
touch "$done_flag"; wait; rm -f "$done_flag"
cat "$out"
