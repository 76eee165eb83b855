#!/usr/bin/env bash
# README command 1: the main job on its embedded default (sets up .venv first when needed).
# The closed-loop demo: the simulator stands in for the Ackermann car, the whole
# node graph (mapper, labeller, barrier, planner, CBF-QP controller) runs over ROS
# topics, the run is recorded to runs/demo/run.mcap (Foxglove opens it), and
# runs/demo/summary.txt + trajectory.png (h_s and h_p over time) are written.
# Extra arguments go to scripts/demo.sh (e.g. --scene corridor --perception off).
# The real-bag replay: scripts/replay.sh bags/icl_livingroom1.mcap --summary runs/icl_replay
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
exec bash scripts/demo.sh "$@"
