#!/usr/bin/env bash
# README command 2: the whole test suite (sets up .venv first when needed).
# Extra arguments go to pytest, e.g. scripts/test.sh -m "not slow" -k barrier
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
exec .venv/bin/python -m pytest -q "$@"
