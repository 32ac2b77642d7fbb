"""Write the shipped DBC files (``drivers/dbc/<robot>.dbc``) from the sim target's nodes.

``python -m sim_target.dbc [DIR]``: one DBC per robot and bus profile (``<robot>.dbc``, ``<robot>_fd.dbc``), built by
:func:`drivers.protocol.dbc.build_database` from the object dictionaries of the nodes that
``python -m sim_target --robot R`` runs (its default scenario), so each joint's torque
scale is the one its 0x2000 reports. ``tests/test_dbc.py`` checks the shipped files.
"""
from __future__ import annotations

import sys
from pathlib import Path

from drivers.protocol.dbc import DBC_DIR, BusNode, generate_dbc
from scenario import load_scenario

ROBOT_SCENARIOS = {"lwa3": "lwa3-sinusoid", "planar3": "planar-ideal"}
"""The scenario each shipped DBC is generated from (the sim target's default per robot)."""
FD_SUFFIX = "_fd"
"""``<robot>_fd.dbc``: the same bus on the CAN FD profile (``bus.fd: true``)"""
DBC_NAMES = tuple(name for robot in ROBOT_SCENARIOS for name in (robot, robot + FD_SUFFIX))
"""every shipped DBC, by file stem"""


def bus_nodes(robot: str) -> list[BusNode]:
    """The nodes of ``robot``'s bus, with the dictionaries the simulated nodes hold
    (``<robot>_fd``: on the CAN FD profile as it defaults, so with the arm hub)."""
    from sim_target.arm import SimArm
    fd = robot.endswith(FD_SUFFIX)
    robot = robot.removesuffix(FD_SUFFIX)
    if robot not in ROBOT_SCENARIOS:
        raise ValueError(f"unknown robot {robot!r}: expected one of {sorted(ROBOT_SCENARIOS)}")
    arm = SimArm(load_scenario(ROBOT_SCENARIOS[robot], ["bus.fd=true"] if fd else ()))
    return [BusNode(n.node_id, n.store.od) for n in arm.nodes]


def generate(name: str) -> str:
    """The DBC text of a shipped file stem: ``lwa3``, or ``lwa3_fd`` for its CAN FD profile."""
    return generate_dbc(bus_nodes(name), fd=name.endswith(FD_SUFFIX))


def write_all(directory: Path = DBC_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name in DBC_NAMES:
        p = directory / f"{name}.dbc"
        p.write_text(generate(name), encoding="ascii")
        out.append(p)
    return out


if __name__ == "__main__":
    for p in write_all(Path(sys.argv[1]) if len(sys.argv) > 1 else DBC_DIR):
        print(f"wrote {p}")
