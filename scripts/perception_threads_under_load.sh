#!/usr/bin/env bash
# I + pose gradient timings (semsafe bench perception, cold and reuse) on 1 and 2 threads,
# with OpenMP's passive waiting (the package default) and with active (spinning) waiting,
# under three loads: idle; a busy Python loop on a core (nice 0); and a torch job on
# 2 threads (300x300 matmuls with short sleeps, as the mapper node's fusion does) running
# under the same OMP_WAIT_POLICY as the bench, i.e. the whole package on that setting.
# docs/perception.md, "Threads under load", quotes its output.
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
stop_busy() {
    if [[ -n "$busy_pid" ]]; then kill "$busy_pid" 2>/dev/null || true; wait "$busy_pid" 2>/dev/null || true; fi
    busy_pid=""
}
trap stop_busy EXIT
for load in idle busy torch; do
    for policy in PASSIVE ACTIVE; do
        if [[ $load == busy ]]; then
            .venv/bin/python -c 'while True: pass' & busy_pid=$!
        elif [[ $load == torch ]]; then
            OMP_WAIT_POLICY=$policy .venv/bin/python -c '
import time, torch
torch.set_num_threads(2)
a = torch.randn(300, 300)
while True:
    for _ in range(50):
        a @ a
    time.sleep(0.002)' & busy_pid=$!
        fi
        sleep 2
        for threads in 1 2; do
            line=$(OMP_WAIT_POLICY=$policy "${BENCH[@]}" --threads "$threads" "${ARGS[@]}" \
                   | grep ' masked ' | sed 's/^ *//')
            echo "$load, OMP_WAIT_POLICY=$policy, $threads thread(s): $line"
        done
        stop_busy
    done
done
