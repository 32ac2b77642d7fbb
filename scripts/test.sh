#!/usr/bin/env bash
# Set up the virtualenv (if needed) and run the whole test suite on the host.
# vcan tests are skipped here unless vcan0 exists; .ci/run runs them in the UML guest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
set +e
.venv/bin/python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then echo "test.sh: pytest collected no tests" >&2; exit 1; fi
exit "$rc"
