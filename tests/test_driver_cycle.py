"""ArmDriver's cyclic path against frames the test plays itself (no sim): late TPDOs,
stale reuse limits, send failures. Real time on the in-process bus."""
from __future__ import annotations

import itertools

import can
import pytest

from drivers import codec as c
from drivers.bus import open_bus
from drivers.driver import ArmDriver
from drivers.errors import NodeTimeout

_ids = itertools.count()


@pytest.fixture
def pair():
    ch = f"virtual:drvcycle-{next(_ids)}"
    master, node = open_bus(ch), open_bus(ch)
    drv = ArmDriver(master, [1, 2], ft_id=None, period_ns=10_000_000, lockstep=False,
                    rx_deadline_ns=3_000_000, max_stale_cycles=2)
    drv._cycle = 5  # past the start-up watchdog of cycle 0
    yield drv, node
    master.shutdown()
    node.shutdown()


def tpdo(node: can.BusABC, nid: int, q: float) -> None:
    node.send(can.Message(arbitration_id=0x180 + nid, is_extended_id=False,
                          data=c.encode_joint_tpdo1(q, 0.0, 0.0, 0.01)))


def test_a_late_tpdo_is_counted_and_never_taken_as_the_next_cycles_answer(pair):
    drv, node = pair
    tpdo(node, 1, 0.111)  # joint 1's answer to the previous SYNC, after its deadline
    drv.sync()
    tpdo(node, 1, 0.222)
    tpdo(node, 2, 0.333)
    st = drv.collect()
    assert st.q == pytest.approx([0.222, 0.333], abs=1e-6)
    assert st.missing == ()
    assert drv.stats.late_frames == 1


def test_stale_values_are_reused_at_most_max_stale_cycles_then_the_node_is_named(pair):
    drv, node = pair
    for k in range(2):
        drv.sync()
        tpdo(node, 2, 0.5)
        st = drv.collect()
        assert st.missing == (1,)
        assert drv.stats.stale_uses == k + 1
    drv.sync()
    tpdo(node, 2, 0.5)
    with pytest.raises(NodeTimeout, match=r"node 1 missed its TPDO for 3 consecutive cycles") as ei:
        drv.collect()
    assert ei.value.node_ids == (1,)
    assert drv.positions()[0] == 0.0  # the last value, never invented
