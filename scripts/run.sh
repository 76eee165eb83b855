#!/usr/bin/env bash
# README command 1: the main job on its embedded default (sets up .venv first when needed).
# Now: replay the bundled real RGB-D bag through the whole node graph, record the
# outputs to runs/icl_replay/outputs.mcap (Foxglove opens it) and write a summary.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
exec bash scripts/replay.sh bags/icl_livingroom1.mcap --summary runs/icl_replay "$@"
