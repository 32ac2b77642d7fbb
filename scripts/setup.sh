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
# the compiled kernels (numba, cached in __pycache__) once, here, rather than in the first
# run (~20 s): a 10 ms lock-step run of each robot and compensation compiles them all;
# again only when a source file of the packages that hold kernels changed
warm=.venv/.lwa3-hil-kernels
if [ ! -f "$warm" ] || [ -n "$(find controller sim_target drivers scenario -name '*.py' -newer "$warm" | head -1)" ]; then
    echo "setup.sh: compiling the numba kernels into __pycache__ (after an install or a change of their" \
         "sources; 10-40 s, once) ..." >&2
    t0=$SECONDS
    # numba checks a cached kernel against its own file only: one that calls a kernel of
    # another file (the NRIC step calls scenario/chain.py's) would load stale after that
    # file changed; so every cached kernel goes and all compile afresh
    find controller sim_target drivers scenario -name '*.nbi' -delete -o -name '*.nbc' -delete
    if .venv/bin/python - <<'PY' >.venv/warm.log 2>&1
import tempfile
from pathlib import Path
from hil.run import run
with tempfile.TemporaryDirectory() as d:
    for name in ("planar-friction", "lwa3-sinusoid"):
        for comp in ("nric", "dob", "friction_ff"):
            out = Path(d) / f"{name}-{comp}.mcap"
            rc = run(name, bus=f"virtual:warm-{name}-{comp}", compensation=comp, mode="lockstep", duration=0.01,
                     out=str(out), quiet=True, force=True)
            assert rc == 0, f"{name} {comp}: exit {rc}"
PY
    then
        touch "$warm"
        echo "setup.sh: kernels compiled in $((SECONDS - t0)) s" >&2
    else
        cat .venv/warm.log >&2
        echo "setup.sh: compiling the kernels failed (log above, also in .venv/warm.log)" >&2
        exit 1
    fi
fi
