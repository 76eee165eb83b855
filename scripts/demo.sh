#!/usr/bin/env bash
# The closed-loop demo: sim_robot (the simulator as the car, Ackermann, lockstep) + the
# whole node graph over ROS topics, recorded to MCAP, stopped at the goal or a timeout,
# with a summary and a trajectory / h_s / h_p plot (semsafe_ros/ros/demo.py).
#
#   scripts/demo.sh [--out runs/demo] [--scene room|corridor|office|hall] [--seed 0]
#                   [--perception on|off|auto] [--sim-seconds 40] [--timeout 150]
#
# Writes OUT/run.mcap (Foxglove: config/foxglove_layout.json), OUT/summary.json,
# OUT/summary.txt, OUT/trajectory.png, OUT/logs/<node>.log. Exit 0 when the run had
# no ground-truth collision, 3 when it had one, 1 on a start-up failure.
set -uo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="$ROOT/.venv/bin/python"
[ -x "$PY" ] || PY="$(command -v python3)"
case "${1:-}" in -h|--help) sed -n '2,11p' "$0"; exit 0 ;; esac
# every child of the demo runs in its own session; the Python supervisor stops them
exec "$PY" -m semsafe_ros.ros.demo "$@"
