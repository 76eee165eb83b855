#!/usr/bin/env bash
# The headline benchmarks, one after another, with the machine they ran on: the figures of
# docs/BENCHMARKS.md's summary table. Run it on an otherwise idle machine (about 15 min on
# 2 cores); every command's output goes to OUT/<name>.txt and is echoed.
#
#   scripts/bench_headline.sh [OUT]        (default runs/bench-headline-<UTC date>)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/bench-headline-$(date -u +%Y%m%dT%H%M)}
mkdir -p "$OUT"
BIN=.venv/bin
[ -x "$BIN/semsafe" ] || { echo "no $BIN/semsafe: run scripts/setup.sh first" >&2; exit 1; }
# The node-graph latency bench starts ROS processes: keep their discovery on this machine.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST

{
    echo "date: $(date -u '+%Y-%m-%d %H:%M UTC')"
    echo "code: $(git rev-parse --short HEAD)$(git diff --quiet || echo ' + uncommitted changes')"
    echo "cpu: $(nproc) cores, $(lscpu | sed -n 's/^Model name: *//p')"
    echo "load average at start: $(cut -d' ' -f1-3 /proc/loadavg)"
} | tee "$OUT/machine.txt"

run() {   # run NAME COMMAND...: time it, keep its output, note the load average after it
    local name=$1; shift
    echo; echo "== $name: $*" | tee "$OUT/$name.txt"
    local t0=$SECONDS
    "$@" 2>&1 | tee -a "$OUT/$name.txt"
    echo "-- $name: $((SECONDS - t0)) s wall, load average $(cut -d' ' -f1-3 /proc/loadavg)" \
        | tee -a "$OUT/$name.txt"
}

run barrier "$BIN/semsafe" bench barrier
run map "$BIN/semsafe" bench map
run qp "$BIN/semsafe" bench qp
run mapping "$BIN/semsafe" bench mapping --speed-only
run perception "$BIN/semsafe" bench perception --models footprint --modes autograd --threads 2 \
    --scenes plant,room --masked 5000,20000 --resolutions 80x60 --repeats 10
for trig in barrier timer; do
    run "latency-$trig" "$BIN/python" -m semsafe_ros.ros.latency --gaussians 300000 \
        --trigger "$trig" --seconds 20
done
run latency-timer-100hz "$BIN/python" -m semsafe_ros.ros.latency --gaussians 300000 \
    --trigger timer --controller-rate 100 --seconds 20
run safety-table-100k "$BIN/semsafe" experiment safety-table --trials 100 --workers 2 \
    --set sizes=100000 --set cs=0.9 --set baseline_trials=0 --out "$OUT/safety-table-100k"
echo; echo "all outputs in $OUT"
