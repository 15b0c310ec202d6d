#!/usr/bin/env bash
# Kills the recorder (SIGKILL) at 200 random moments and checks every closed
# episode reads whole and the open one recovers with at most a second lost.
# The test suite does the same 20 times. Usage: scripts/kill-test.sh [KILLS]
set -euo pipefail
cd "$(dirname "$0")/.."
venv="$PWD/.venv"
export VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" LIBTORCH_USE_PYTORCH=1
CATHNAV_KILLS="${1:-200}" cargo test --test recordings killed_recordings_lose_at_most_a_second -- --nocapture
