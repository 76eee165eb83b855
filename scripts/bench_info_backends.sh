#!/usr/bin/env bash
# The mapper's speed with the information model's compiled moment sums against the torch
# row bands: `semsafe bench mapping --speed-only` with each --info-backend, alternately, so
# that both see the same machine (a shared VM's speed moves from minute to minute).
#
#   scripts/bench_info_backends.sh [REPEATS]      (default 2; about 80 s per run on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
REPEATS=${1:-2}
BIN=.venv/bin
[ -x "$BIN/semsafe" ] || { echo "no $BIN/semsafe: run scripts/setup.sh first" >&2; exit 1; }
echo "date: $(date -u '+%Y-%m-%d %H:%M UTC'); code: $(git rev-parse --short HEAD)$(git diff --quiet || echo ' + uncommitted changes')"
echo "cpu: $(nproc) cores, $(lscpu | sed -n 's/^Model name: *//p'); load average $(cut -d' ' -f1-3 /proc/loadavg)"
for ((i = 1; i <= REPEATS; i++)); do
    for backend in torch numba; do
        echo "== repeat $i, --info-backend $backend"
        "$BIN/semsafe" bench mapping --speed-only --info-backend "$backend" | grep -v '^machine'
    done
done
