#!/usr/bin/env bash
# Replay a bag through the whole node graph, record the outputs, write a summary.
#
#   scripts/replay.sh BAG [--summary RUN_DIR] [--rate R] [--perception on|off]
#                     [--params FILE] [--settle S]
#
# Starts the graph (as scripts/bringup.sh), records the graph's outputs plus
# the camera and odometry to RUN_DIR/outputs.mcap (Foxglove opens it; layout in
# config/foxglove_layout.json), plays BAG, waits S seconds (default 3) for the
# last frames to go through, stops everything and writes RUN_DIR/summary.json
# and RUN_DIR/summary.txt. Default RUN_DIR: runs/replay-<UTC time>. Exit 0 when
# the graph ran and produced commands; 1 on any error (all children stopped).
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=scripts/graph.sh
source "$ROOT/scripts/graph.sh"

[ $# -ge 1 ] || { sed -n '2,12p' "$0"; exit 2; }
case "$1" in -h|--help) sed -n '2,12p' "$0"; exit 0 ;; esac
BAG="$1"; shift
RUN_DIR="$ROOT/runs/replay-$(date -u +%Y%m%d-%H%M%S)"
RATE=1.0
PERCEPTION=off
PARAMS="$ROOT/config/semsafe.yaml"
SETTLE=3
while [ $# -gt 0 ]; do
    case "$1" in
        --summary|--run-dir) RUN_DIR="$2"; shift 2 ;;
        --rate) RATE="$2"; shift 2 ;;
        --perception) PERCEPTION="$2"; shift 2 ;;
        --params) PARAMS="$2"; shift 2 ;;
        --settle) SETTLE="$2"; shift 2 ;;
        *) echo "replay: unknown option $1" >&2; exit 2 ;;
    esac
done
[ -e "$BAG" ] || { echo "replay: bag $BAG not found" >&2; exit 1; }
[ -f "$PARAMS" ] || { echo "replay: params file $PARAMS not found" >&2; exit 1; }
case "$PERCEPTION" in on) BX="-p perception.enabled:=true" ;; off) BX="" ;;
    *) echo "replay: --perception on|off" >&2; exit 2 ;; esac

graph_env
graph_traps
SEMSAFE="$(graph_semsafe)" || exit 1
mkdir -p "$RUN_DIR/logs"
OUT="$RUN_DIR/outputs.mcap"
rm -f "$OUT"

graph_start_nodes "$RUN_DIR" "$PARAMS" "$BX" "${GRAPH_NODES_ALL[@]}" || exit 1
graph_start recorder "$RUN_DIR/logs/recorder.log" "$SEMSAFE" bag record --out "$OUT" --topics \
    /map/gaussians /map/labelled /barrier_state /barrier_markers /plan /drive /cmd_vel \
    /cbf_qp/state /diagnostics /odom /goal_pose /camera/color/image_raw
RECORDER=$((${#GRAPH_PIDS[@]} - 1))

# Wait until every node is in the graph (their diagnostics start within a second).
sleep 4
if ! dead="$(graph_alive)"; then
    echo "replay: $dead exited during start-up (see $RUN_DIR/logs/$dead.log)" >&2
    exit 1
fi
echo "playing $BAG at rate $RATE"
if ! "$SEMSAFE" bag play "$BAG" --rate "$RATE" --json >"$RUN_DIR/play.json" 2>"$RUN_DIR/logs/play.log"; then
    echo "replay: bag play failed (see $RUN_DIR/logs/play.log)" >&2
    exit 1
fi
sleep "$SETTLE"
if ! dead="$(graph_alive)"; then
    echo "replay: $dead exited during the replay (see $RUN_DIR/logs/$dead.log)" >&2
    exit 1
fi
# Recorder first (it closes the MCAP), then the nodes.
graph_stop_one "$RECORDER"
graph_stop_all
"$SEMSAFE" bag summary "$OUT" --out "$RUN_DIR/summary.json" | tee "$RUN_DIR/summary.txt"
PY="$ROOT/.venv/bin/python"; [ -x "$PY" ] || PY=python3
"$PY" - "$RUN_DIR/summary.json" <<'EOF' || exit 1
import json, sys
s = json.load(open(sys.argv[1]))
bad = []
if not s['map']['messages']:
    bad.append('no map was published')
if not s['barrier_state']['messages']:
    bad.append('no barrier state was published')
if not s['commands']['messages']:
    bad.append('no command was published')
if bad:
    print('replay: FAILED: ' + '; '.join(bad), file=sys.stderr)
    sys.exit(1)
EOF
echo "replay: outputs in $OUT, summary in $RUN_DIR/summary.json"
