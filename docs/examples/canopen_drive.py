"""Drive one simulated joint from the python ``canopen`` package's CiA 402 class.

    python -m sim_target --robot lwa3 --bus socketcan:vcan0 &      # the simulated arm
    .venv/bin/python docs/examples/canopen_drive.py socketcan vcan0 [NODE_ID] [TORQUE_NM]

Only the shipped EDS and canopen: NMT start, ``setup_402_state_machine()`` (reads the
PDO mapping over SDO), SYNC and RPDO1 every 10 ms, cyclic synchronous torque, operation
enabled (the joint's brake opens), a target torque for half a second while the position
comes back in TPDO1, then switch on disabled (the brake closes). The test suite runs
:func:`drive` against the in-process bus (``tests/test_interop_canopen.py``).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import canopen
from canopen.profiles.p402 import BaseNode402

EDS = Path(__file__).resolve().parents[2] / "drivers" / "eds" / "lwa3_joint.eds"
PERIOD_S = 0.01


def drive(network: canopen.Network, node_id: int = 7, torque_nm: float = 0.5,
          hold_s: float = 0.5) -> list[tuple[float, float]]:
    """Enable ``node_id``, command ``torque_nm`` for ``hold_s``, disable; returns the
    (time [s], position [rad]) samples received in TPDO1 meanwhile."""
    node = BaseNode402(node_id, str(EDS))
    network.add_node(node)
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine()              # TPDO2 = statusword + mode display, RPDO1 = controlword
    scale = node.sdo["Torque PDO scale"].raw * 1e-6  # N m per count of 0x2003/0x2002
    network.sync.start(PERIOD_S)
    node.rpdo[1]["Target torque (PDO)"].raw = 0
    node.rpdo[1].start(PERIOD_S)                # synchronous RPDO: sent with every SYNC
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"  # 0x6060; confirmed through 0x6061
    node.state = "OPERATION ENABLED"            # shutdown, switch on, enable operation
    samples = []
    node.rpdo[1]["Target torque (PDO)"].raw = round(torque_nm / scale)
    t0 = time.monotonic()
    while time.monotonic() - t0 < hold_s:
        if node.tpdo[1].wait_for_reception(1.0) is not None:
            samples.append((time.monotonic() - t0, node.tpdo[1]["Position actual value"].raw * 1e-6))
    node.rpdo[1]["Target torque (PDO)"].raw = 0
    node.state = "SWITCH ON DISABLED"           # the brake closes
    node.rpdo[1].stop()
    network.sync.stop()
    return samples


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    net = canopen.Network()
    net.connect(interface=argv[0], channel=argv[1])
    try:
        samples = drive(net, int(argv[2]) if len(argv) > 2 else 7, float(argv[3]) if len(argv) > 3 else 0.5)
    finally:
        net.disconnect()
    print(f"{len(samples)} positions received: {samples[0][1]:.6f} -> {samples[-1][1]:.6f} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
