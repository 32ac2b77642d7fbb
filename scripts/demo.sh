#!/usr/bin/env bash
# Set up the virtualenv (if needed) and run the main job: the paper's friction scenario
# (3-DOF planar arm, 100:1 drives, stick-slip friction) with and without NRIC, over the
# bus (vcan0 if present, else an in-process virtual bus), in lock-step; then compare the
# two logs with hil inspect (identified stiffness and damping per axis vs the desired).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/hil run planar-friction --lockstep --out logs/demo-nric.mcap "$@"
.venv/bin/hil run planar-friction --lockstep --no-nric --out logs/demo-nonric.mcap "$@"
.venv/bin/hil inspect logs/demo-nric.mcap logs/demo-nonric.mcap --plot logs/demo.png
