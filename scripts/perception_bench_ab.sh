#!/usr/bin/env bash
# The perception bench (cold I + pose gradient) of an older source tree and of this checkout,
# alternately, so that the machine's changing speed hits both alike.
#
#   git archive <commit> | tar -x -C /tmp/old      # an export of the older code
#   scripts/perception_bench_ab.sh /tmp/old [--rounds 3] [--threads 1] [--scenes plant] \
#       [--masked 20000] [--resolutions 80x60] [--cpus 0]
#
# Each run is `semsafe bench perception --models footprint --modes autograd --repeats 5`
# with the options above, started from the tree's own directory: Python puts the working
# directory of `python -c` first on sys.path, ahead of this checkout's editable install
# (PYTHONPATH alone does not: the install's import hook wins, and both runs would time this
# checkout). Each line printed names the tree and the module it imported.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
old="${1:?usage: perception_bench_ab.sh OLD_TREE [--rounds N] [--threads T] [--scenes S] [--masked M] [--resolutions R] [--cpus C]}"
shift
old="$(cd "$old" && pwd)"
rounds=3 threads=1 scenes=plant masked=20000 res=80x60 cpus=""
while [ $# -gt 0 ]; do
    case "$1" in
        --rounds) rounds="$2"; shift 2 ;;
        --threads) threads="$2"; shift 2 ;;
        --scenes) scenes="$2"; shift 2 ;;
        --masked) masked="$2"; shift 2 ;;
        --resolutions) res="$2"; shift 2 ;;
        --cpus) cpus="$2"; shift 2 ;;
        *) echo "unknown option $1" >&2; exit 2 ;;
    esac
done
py="$here/.venv/bin/python"
[ -x "$py" ] || { echo "no $py: run scripts/setup.sh first" >&2; exit 1; }
splat="$(cd "$here/.." && pwd)/shared/data/splats/plant.ply"
[ -f "$splat" ] || { echo "plant.ply not found at $splat" >&2; exit 1; }
pin=()
[ -n "$cpus" ] && pin=(taskset -c "$cpus")
echo "# $(date -u +%FT%TZ) $(nproc) cores, load $(cut -d' ' -f1 /proc/loadavg); old: $old; new: $here"
for i in $(seq "$rounds"); do
    for tree in "$old" "$here"; do
        (cd "$tree" && "${pin[@]}" "$py" -c "
import sys
import semsafe_ros.render.footprint as f
print('# imported', f.__file__, flush=True)
from semsafe_ros.cli import main
sys.argv = ['semsafe'] + sys.argv[1:]
main()" bench perception --models footprint --modes autograd --threads "$threads" \
            --masked "$masked" --resolutions "$res" --repeats 5 --scenes "$scenes" \
            --map "$splat" 2>&1 | grep -E '^# imported|footprint/autograd' \
            | sed "s|^|round $i $( [ "$tree" = "$old" ] && echo old || echo new ): |")
    done
done
