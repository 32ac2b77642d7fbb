"""Write the shipped DCF files (``drivers/eds/<robot>_<device>_<node id>.dcf``) from the sim target's nodes.

``python -m sim_target.dcf [DIR]``: one DCF per node of each shipped robot, built by
:func:`drivers.protocol.eds.generate_dcf` from the dictionary that node holds in the sim
(its default scenario, :data:`sim_target.dbc.ROBOT_SCENARIOS`, on the CAN FD profile as it
defaults, so the arm hub is there too; the joints' and the F/T sensor's dictionaries are the
same on both profiles). So each joint's name 0x1008, torque scale 0x2000, rated torque
0x6076, position limits 0x607D, gear ratio 0x6091 ... are the values that joint reports,
where its device type's EDS has the generic defaults. ``tests/test_od_eds.py`` checks the
shipped files.
"""
from __future__ import annotations

import sys
from pathlib import Path

from drivers.protocol.eds import EDS_DIR, generate_dcf
from drivers.protocol.od import DEVICE_NAME_INDEX
from scenario import load_scenario
from sim_target.dbc import ROBOT_SCENARIOS


def _kind(node, robot: str) -> tuple[str, str]:
    """(file name part, the EDS of its device type) of a sim node of ``robot``."""
    from sim_target.devices import FtNode, HubNode, JointNode
    if isinstance(node, JointNode):
        return "joint", "lwa3_joint.eds"
    if isinstance(node, FtNode):
        return "ft_sensor", "ft_sensor.eds"
    if isinstance(node, HubNode):
        return "fd_hub", f"{robot}_fd_hub.eds"
    raise TypeError(f"no DCF for a {type(node).__name__}")


def robot_nodes(robot: str) -> list:
    """The sim nodes of ``robot`` (its default scenario, CAN FD profile, so with the arm hub)."""
    from sim_target.arm import SimArm
    if robot not in ROBOT_SCENARIOS:
        raise ValueError(f"unknown robot {robot!r}: expected one of {sorted(ROBOT_SCENARIOS)}")
    return SimArm(load_scenario(ROBOT_SCENARIOS[robot], ["bus.fd=true"])).nodes


def dcf_files() -> dict[str, tuple[str, str, object]]:
    """Every shipped DCF: file name -> (robot, its device type's EDS, the sim node)."""
    out = {}
    for robot in ROBOT_SCENARIOS:
        for node in robot_nodes(robot):
            kind, eds = _kind(node, robot)
            out[f"{robot}_{kind}_{node.node_id}.dcf"] = (robot, eds, node)
    return out


def generate_all() -> dict[str, str]:
    """file name -> DCF text, for every shipped DCF."""
    out = {}
    for name, (robot, eds, node) in dcf_files().items():
        od = node.store.od
        node_name = next(e.default for e in od if e.index == DEVICE_NAME_INDEX)
        out[name] = generate_dcf(od, node.node_id, name, eds_name=eds, node_name=node_name, network_name=robot)
    return out


def write_all(directory: Path = EDS_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, text in generate_all().items():
        p = directory / name
        p.write_text(text, encoding="ascii")
        out.append(p)
    return out


if __name__ == "__main__":
    for p in write_all(Path(sys.argv[1]) if len(sys.argv) > 1 else EDS_DIR):
        print(f"wrote {p}")
