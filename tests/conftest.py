"""Shared test setup: the ``vcan`` marker's skip/fail policy.

vcan tests need a real SocketCAN ``vcan0`` (inside the user-mode Linux guest .ci/run boots where the host kernel has no CAN, or
natively after ``modprobe vcan`` on a normal Linux machine). They are skipped where vcan0
cannot be opened, and fail instead when ``REQUIRE_VCAN=1`` (so a broken guest cannot pass).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from drivers.bus import socketcan_available  # noqa: E402


SERIAL_FILES = frozenset({"test_timing.py", "test_realtime.py", "test_daemon_processes.py", "test_reliability.py",
                          "test_steady_state.py", "test_sweep.py", "test_udp_bus.py", "test_controller_summary.py",
                          "test_replay_realtime.py"})
"""files whose tests run alone on the machine (marked ``serial``): real time over
udp_multicast judged against the machine's stalls, a real-time run in process, sweeps that
size themselves to the CPUs; scripts/test.sh runs the rest first on every CPU (xdist)"""


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SERIAL_FILES or "timing" in item.keywords:
            item.add_marker(pytest.mark.serial)
    if socketcan_available("vcan0"):
        return
    require = os.environ.get("REQUIRE_VCAN") == "1"
    for item in items:
        if "vcan" in item.keywords:
            if require:
                item.add_marker(pytest.mark.usefixtures("_vcan_required_but_missing"))
            else:
                item.add_marker(pytest.mark.skip(reason="vcan0 cannot be opened here ('modprobe vcan' and 'ip link add vcan0 type vcan', or the kernel .ci/run boots)"))


@pytest.fixture
def _vcan_required_but_missing():
    pytest.fail("REQUIRE_VCAN=1 but vcan0 cannot be opened (AF_CAN missing or no vcan0 interface)")


@pytest.fixture
def python_exe() -> str:
    """The interpreter running the tests, by absolute path (no pyenv shims in the UML guest)."""
    return sys.executable
