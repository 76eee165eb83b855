#!/usr/bin/env bash
# Start the whole semsafe node graph with the config file (no launch files).
#
#   scripts/bringup.sh [--params config/semsafe.yaml] [--run-dir runs/X]
#                      [--perception on|off] [--nodes n1,n2,...]
#
# Uses `ros2 run semsafe_ros <node>` where ros2cli exists, the venv's
# executables otherwise. Logs go to RUN_DIR/logs/<node>.log. Runs until Ctrl-C
# or SIGTERM, or until a node dies (then stops the rest and exits 1); every
# child is stopped on the way out.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=scripts/graph.sh
source "$ROOT/scripts/graph.sh"

PARAMS="$ROOT/config/semsafe.yaml"
RUN_DIR="$ROOT/runs/bringup-$(date -u +%Y%m%d-%H%M%S)"
PERCEPTION=off
NODES="$(IFS=,; echo "${GRAPH_NODES_ALL[*]}")"
while [ $# -gt 0 ]; do
    case "$1" in
        --params) PARAMS="$2"; shift 2 ;;
        --run-dir) RUN_DIR="$2"; shift 2 ;;
        --perception) PERCEPTION="$2"; shift 2 ;;
        --nodes) NODES="$2"; shift 2 ;;
        -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
        *) echo "bringup: unknown option $1" >&2; exit 2 ;;
    esac
done
[ -f "$PARAMS" ] || { echo "bringup: params file $PARAMS not found" >&2; exit 1; }
case "$PERCEPTION" in on) BX="-p perception.enabled:=true" ;; off) BX="" ;;
    *) echo "bringup: --perception on|off" >&2; exit 2 ;; esac

graph_env
graph_traps
mkdir -p "$RUN_DIR"
IFS=, read -r -a NODE_LIST <<<"$NODES"
graph_start_nodes "$RUN_DIR" "$PARAMS" "$BX" "${NODE_LIST[@]}" || exit 1
echo "graph up; logs in $RUN_DIR/logs (Ctrl-C to stop)"
while true; do
    if ! dead="$(graph_alive)"; then
        echo "bringup: $dead exited; stopping the graph (see $RUN_DIR/logs/$dead.log)" >&2
        graph_stop_all
        exit 1
    fi
    sleep 0.5
done
