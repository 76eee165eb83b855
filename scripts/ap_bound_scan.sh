#!/usr/bin/env bash
# The known-map bound of the active-perception experiment across settings.
#
# For each setting: ours, safety-only and the known-map reference (the same controller on the
# whole map known from the start) on room, corridor and office seeds 0-2, then
# scripts/ap_compare.py's per-scene table and medians. known-map / safety-only is the lowest
# goal-time ratio any perception method can reach there: the issue's 30% needs it <= 0.7.
#
#   bash scripts/ap_bound_scan.sh [OUT_DIR] [NAME ...]     (default runs/ap-bound, every setting)
#   KINDS=room,corridor,office,hall bash scripts/ap_bound_scan.sh ...   (other scene kinds)
#
# About 2-3 min per setting with 2 workers on the 2-core machine; the trials are deterministic.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/ap-bound}
shift || true
declare -A SETS=(
  [default]=""
  [pitch15]="--set camera_pitch_deg=15"
  [gamma-s-0.3]="--set gamma_s=0.3"
  [v-1.0]="--set v_des=1.0"
  [k30]="--set info_noise_scale=30"
  [prior-std-0.5]="--set prior_std=0.5"
  [pitch15-k30-gamma-s-0.5]="--set camera_pitch_deg=15 --set info_noise_scale=30 --set gamma_s=0.5"
  [geometry-planner]="--set risk_inflation=false"
  [mask-on-plain-path]="--set ours_mask_path=plain"
  [geometry-planner-pitch15]="--set risk_inflation=false --set camera_pitch_deg=15"
  [geometry-planner-pitch15-k30]="--set risk_inflation=false --set camera_pitch_deg=15 --set info_noise_scale=30"
  [geometry-planner-pitch15-prior-0.6]="--set risk_inflation=false --set camera_pitch_deg=15 --set prior_fraction=0.6"
  [geometry-planner-pitch15-prior-1.0]="--set risk_inflation=false --set camera_pitch_deg=15 --set prior_fraction=1.0"
  [geometry-planner-pitch15-gamma-s-0.5]="--set risk_inflation=false --set camera_pitch_deg=15 --set gamma_s=0.5"
  [geometry-planner-pitch15-prior-0.6-k30]="--set risk_inflation=false --set camera_pitch_deg=15 --set prior_fraction=0.6 --set info_noise_scale=30"
  [hfov-40]="--set hfov_deg=40"
  [v-1.0-gamma-s-0.3]="--set v_des=1.0 --set gamma_s=0.3"
)
ORDER=(default pitch15 gamma-s-0.3 v-1.0 k30 prior-std-0.5 pitch15-k30-gamma-s-0.5
       geometry-planner mask-on-plain-path geometry-planner-pitch15 geometry-planner-pitch15-k30
       geometry-planner-pitch15-prior-0.6 geometry-planner-pitch15-prior-1.0
       geometry-planner-pitch15-gamma-s-0.5 geometry-planner-pitch15-prior-0.6-k30
       hfov-40 v-1.0-gamma-s-0.3)
[ $# -gt 0 ] && ORDER=("$@")
PY=.venv/bin/python
mkdir -p "$OUT"
echo "machine: $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs); code $(git rev-parse --short HEAD)$(git diff --quiet || echo '+edits')"
for name in "${ORDER[@]}"; do
  [ -n "${SETS[$name]+x}" ] || { echo "unknown setting $name (${ORDER[*]})" >&2; exit 2; }
  t0=$(date +%s)
  # shellcheck disable=SC2086
  # the three kinds of the documented scan (the hall kind came later: KINDS=... to add it)
  .venv/bin/semsafe experiment active-perception --workers 2 --set seeds=3 \
      --set "kinds=${KINDS:-room,corridor,office}" \
      --set methods=ours,safety-only,known-map ${SETS[$name]} --out "$OUT/$name" \
      > "$OUT/$name.log" 2>&1
  echo "== $name (${SETS[$name]:-defaults}), $(( $(date +%s) - t0 )) s"
  $PY scripts/ap_compare.py "$OUT/$name"
done
