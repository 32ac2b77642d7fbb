#!/usr/bin/env bash
# Set up the virtualenv (if needed) and run the whole test suite on the host.
# vcan tests are skipped here unless vcan0 exists; .ci/run runs them in the UML guest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# With no arguments, two stages: every test but the real-time ones (marked serial) on all
# CPUs (pytest-xdist), then the real-time ones alone on the machine, as they must be (they
# judge the stack's timing against the machine's stalls). With arguments: one pytest run.
run() {
    set +e
    .venv/bin/python -m pytest -q "$@"
    local rc=$?
    set -e
    if [ "$rc" -eq 5 ]; then echo "test.sh: pytest collected no tests ($*)" >&2; return 1; fi
    return "$rc"
}
if [ "$#" -gt 0 ]; then
    run "$@"
    exit $?
fi
workers=$(nproc 2>/dev/null || echo 2)
rc=0
run -n "$workers" -m "not serial" || rc=$?
run -m serial || rc=$((rc ? rc : $?))
exit "$rc"
