# Shared by bringup.sh and replay.sh (sourced, not run): start semsafe nodes as
# children, log each to the run folder, and stop every child on Ctrl-C, on
# SIGTERM, on error and at exit. No launch files.
#
# Node command: `ros2 run semsafe_ros <exe>` when ros2cli knows the package,
# else the executable from the repository's .venv, else from PATH.

GRAPH_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
GRAPH_NODES_ALL=(gaussian_mapper semantic_labeler barrier_node astar_planner cbf_controller)
GRAPH_PIDS=()
GRAPH_NAMES=()
GRAPH_STOPPING=0

graph_cmd() {  # graph_cmd EXE -> prints the command prefix
    local exe="$1"
    if command -v ros2 >/dev/null 2>&1 && ros2 pkg prefix semsafe_ros >/dev/null 2>&1; then
        echo "ros2 run semsafe_ros $exe"
    elif [ -x "$GRAPH_ROOT/.venv/bin/$exe" ]; then
        echo "$GRAPH_ROOT/.venv/bin/$exe"
    elif command -v "$exe" >/dev/null 2>&1; then
        command -v "$exe"
    else
        echo "graph: node executable $exe not found (run scripts/setup.sh)" >&2
        return 1
    fi
}

graph_semsafe() {  # the semsafe CLI
    if [ -x "$GRAPH_ROOT/.venv/bin/semsafe" ]; then echo "$GRAPH_ROOT/.venv/bin/semsafe"
    else command -v semsafe || { echo "graph: semsafe CLI not found" >&2; return 1; }; fi
}

graph_start() {  # graph_start NAME LOGFILE CMD... : start a child, remember its pid
    local name="$1" log="$2"; shift 2
    "$@" >"$log" 2>&1 &
    GRAPH_PIDS+=("$!")
    GRAPH_NAMES+=("$name")
    echo "started $name (pid $!, log $log)"
}

graph_start_nodes() {  # graph_start_nodes RUN_DIR PARAMS EXTRA_BARRIER_ARGS NODES...
    local run="$1" params="$2" barrier_extra="$3"; shift 3
    mkdir -p "$run/logs"
    local n cmd
    for n in "$@"; do
        cmd="$(graph_cmd "$n")" || return 1
        local extra=()
        if [ "$n" = barrier_node ] && [ -n "$barrier_extra" ]; then
            # shellcheck disable=SC2206
            extra=($barrier_extra)
        fi
        # shellcheck disable=SC2086
        graph_start "$n" "$run/logs/$n.log" $cmd --ros-args --params-file "$params" "${extra[@]}"
    done
}

graph_alive() {  # 0 if every child still runs; else prints the first dead one
    local i
    for i in "${!GRAPH_PIDS[@]}"; do
        if ! kill -0 "${GRAPH_PIDS[$i]}" 2>/dev/null; then
            echo "${GRAPH_NAMES[$i]}"
            return 1
        fi
    done
    return 0
}

graph_stop_one() {  # graph_stop_one INDEX: SIGTERM (background children of a script
    # ignore SIGINT; the nodes treat SIGTERM as Ctrl-C), then SIGKILL after 8 s
    local pid="${GRAPH_PIDS[$1]}" name="${GRAPH_NAMES[$1]}" t
    kill -0 "$pid" 2>/dev/null || { wait "$pid" 2>/dev/null; return 0; }
    kill -TERM "$pid" 2>/dev/null
    for t in $(seq 1 80); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    if kill -0 "$pid" 2>/dev/null; then
        echo "graph: $name did not stop on SIGTERM, killing it" >&2
        kill -KILL "$pid" 2>/dev/null
    fi
    wait "$pid" 2>/dev/null
    echo "stopped $name (exit $?)"
    return 0
}

graph_stop_all() {  # stop children in reverse start order (controller first)
    [ "$GRAPH_STOPPING" = 1 ] && return 0
    GRAPH_STOPPING=1
    local i
    for ((i=${#GRAPH_PIDS[@]}-1; i>=0; i--)); do graph_stop_one "$i"; done
    GRAPH_PIDS=(); GRAPH_NAMES=()
}

graph_traps() {
    trap 'echo "interrupted: stopping the graph"; graph_stop_all; exit 130' INT
    trap 'echo "terminated: stopping the graph"; graph_stop_all; exit 143' TERM
    trap 'graph_stop_all' EXIT
}

graph_env() {
    export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
    export PYTHONUNBUFFERED=1
    # get_package_share_directory needs the venv prefix on AMENT_PREFIX_PATH.
    if [ -d "$GRAPH_ROOT/.venv" ]; then
        export AMENT_PREFIX_PATH="$GRAPH_ROOT/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
    fi
}
