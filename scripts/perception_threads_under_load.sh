#!/usr/bin/env bash
# I + pose gradient timings (semsafe bench perception, cold and reuse) on 1 and 2 threads,
# with OpenMP's passive waiting (the package default) and with active (spinning) waiting,
# each on an idle machine and with one busy process (nice 19, a Python loop) holding a
# core, as the mapper or a bag player would on the robot. docs/perception.md, "Threads
# under load", quotes its output.
#   scripts/perception_threads_under_load.sh [--scenes plant] [--masked 20000] [--repeats 7]
# (extra arguments go to every bench call). Prints one line per case.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
BENCH=(.venv/bin/semsafe bench perception --models footprint --modes autograd
       --resolutions 80x60)
ARGS=("$@")
[[ " ${ARGS[*]-} " == *" --scenes "* ]] || ARGS+=(--scenes plant)
[[ " ${ARGS[*]-} " == *" --masked "* ]] || ARGS+=(--masked 20000)
[[ " ${ARGS[*]-} " == *" --repeats "* ]] || ARGS+=(--repeats 7)
echo "machine: $(nproc) cores, $(lscpu | sed -n 's/^Model name: *//p'), load $(cut -d' ' -f1 /proc/loadavg)"
busy_pid=""
stop_busy() { [[ -n "$busy_pid" ]] && kill "$busy_pid" 2>/dev/null && wait "$busy_pid" 2>/dev/null; busy_pid=""; }
trap stop_busy EXIT
for load in idle busy; do
    if [[ $load == busy ]]; then
        nice -n 19 .venv/bin/python -c 'while True: pass' & busy_pid=$!
        sleep 1
    fi
    for policy in PASSIVE ACTIVE; do
        for threads in 1 2; do
            line=$(OMP_WAIT_POLICY=$policy "${BENCH[@]}" --threads "$threads" "${ARGS[@]}" \
                   | grep ' masked ' | sed 's/^ *//')
            echo "$load, OMP_WAIT_POLICY=$policy, $threads thread(s): $line"
        done
    done
    stop_busy
done
