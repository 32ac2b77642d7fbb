#!/usr/bin/env bash
# Create .venv and install the project with its test extras (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
stamp=.venv/.lwa3-hil-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    log=.venv/install.log
    if ! { .venv/bin/python -m pip install -q --upgrade pip && .venv/bin/python -m pip install -q -e ".[test]"; } >"$log" 2>&1; then
        cat "$log" >&2
        echo "setup.sh: pip install failed (log above, also in $log)" >&2
        exit 1
    fi
    touch "$stamp"
fi
# the independent MCAP reader of tests/test_foxglove_log.py (Node: @mcap/core, @mcap/support, ajv)
if command -v npm >/dev/null && [ ! -d tests/mcap_reader_node/node_modules/@mcap/core ]; then
    npm ci --prefix tests/mcap_reader_node --no-audit --no-fund >/dev/null 2>&1 \
        || echo "setup.sh: npm ci in tests/mcap_reader_node failed; tests/test_foxglove_log.py installs it when it runs" >&2
fi
