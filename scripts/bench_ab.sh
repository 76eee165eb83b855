#!/usr/bin/env bash
# A `semsafe` benchmark on an earlier revision and on the working tree, alternately, so
# that both see the same machine (a shared VM's speed moves from minute to minute, up to
# 2x between sessions): the before/after of a change, measured in one go.
#
#   scripts/bench_ab.sh REV REPEATS SEMSAFE_ARGS...
#   scripts/bench_ab.sh HEAD~1 3 bench mapping --speed-only --max-frames 120
#
# REV is checked out into a temporary git worktree beside this checkout (so that paths to
# ../shared resolve alike) and run with this .venv (its dependencies must match); each
# side's numba kernels are compiled before the first run.
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -ge 3 ] || { sed -n '2,10p' "$0" >&2; exit 2; }
REV=$1 REPEATS=$2
shift 2
PY=$(pwd)/.venv/bin/python
[ -x "$PY" ] || { echo "no $PY: run scripts/setup.sh first" >&2; exit 1; }
OLD=$(mktemp -d "$(dirname "$(pwd)")/semsafe-ab.XXXXXX")
trap 'git worktree remove --force "$OLD" >/dev/null 2>&1 || rm -rf "$OLD"' EXIT
git worktree add --detach -f "$OLD" "$REV" >/dev/null 2>&1
echo "date: $(date -u '+%Y-%m-%d %H:%M UTC'); before: $(git -C "$OLD" rev-parse --short HEAD) ($REV); after: $(git rev-parse --short HEAD)$(git diff --quiet || echo ' + uncommitted changes')"
echo "cpu: $(nproc) cores, $(lscpu | sed -n 's/^Model name: *//p'); load average $(cut -d' ' -f1-3 /proc/loadavg)"
echo "command: semsafe $*"
WARM='
import importlib
for m in ("semsafe_ros.safety.kernels", "semsafe_ros.mapping.fusion_kernels",
          "semsafe_ros.render.information_kernels"):
    try:
        importlib.import_module(m).compile_kernels()
    except ImportError:
        pass
'
RUN='import sys; from semsafe_ros.cli import main; sys.argv = ["semsafe"] + sys.argv[1:]; sys.exit(main())'
# Each side runs in its own tree: `python -c` puts the working directory first on sys.path,
# before the editable install's entry, so that tree's package is the one imported.
WHERE='import semsafe_ros, os; print("[bench_ab] package:", os.path.dirname(semsafe_ros.__file__))'
(cd "$OLD" && "$PY" -c "$WHERE" && "$PY" -c "$WARM")
"$PY" -c "$WHERE" && "$PY" -c "$WARM"
for ((i = 1; i <= REPEATS; i++)); do
    echo "== repeat $i, before ($REV)"
    (cd "$OLD" && "$PY" -c "$RUN" "$@") | grep -v '^machine'
    echo "== repeat $i, after (working tree)"
    "$PY" -c "$RUN" "$@" | grep -v '^machine'
done
