#!/usr/bin/env bash
# Set up the virtualenv (if needed) and run the main job: bring up the simulated LWA3 over
# the bus (vcan0 if present, else an in-process virtual bus) and show the live joint table.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/hil bus-demo --robot lwa3 "$@"
