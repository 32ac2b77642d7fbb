"""docs/PROTOCOL.md is checked against the code: object tables, COB-IDs, abort codes, budget."""
from __future__ import annotations


from drivers.budget import arm_cycle_budget, frame_bits
from drivers.protocol.docgen import DOC, render
from drivers.protocol.constants import ABORT_CODES, Abort, PACKED_RPDO_COB_IDS

TEXT = DOC.read_text()


def test_object_tables_are_current():
    assert render(TEXT) == TEXT, "docs/PROTOCOL.md object tables are stale: run 'python -m drivers.protocol.docgen'"


def test_every_abort_code_we_produce_is_documented_with_its_meaning():
    for code in Abort:
        if code in (Abort.GENERAL,):
            continue
        assert f"| 0x{int(code):08X} | {ABORT_CODES[int(code)]} |" in TEXT, hex(code)


def test_cob_ids_and_packed_ids():
    for cob in ("| NMT | 0x000 ", "| SYNC | 0x080 ", "| EMCY | 0x080 + id",
                "| SDO server -> client | 0x580 + id", "| heartbeat / boot-up | 0x700 + id"):
        assert cob in TEXT
    assert ", ".join(f"0x{c:X}" for c in PACKED_RPDO_COB_IDS) in TEXT


def test_worked_budget_numbers():
    assert f"SYNC (1 byte) {frame_bits(1)}, RPDO1 (4) {frame_bits(4)}" in TEXT
    for n, period, packed in ((3, 1_000_000, False), (3, 1_000_000, True), (7, 3_003_003, False),
                              (7, 2_000_000, False), (7, 2_000_000, True), (7, 1_000_000, False)):
        b = arm_cycle_budget(n, period, packed=packed)
        assert f"{b.bits_worst:g} | {b.load_worst:.1%} |" in TEXT, (n, period, packed, b.bits_worst, b.load_worst)


def test_the_can_utils_recipe_does_what_it_says():
    """The cansend lines of "From can-utils", fed to the simulated arm in order: each
    answers as its comment says."""
    import re
    from scenario import load_scenario
    from sim_target.arm import SimArm
    block = TEXT[TEXT.index("### From can-utils"):TEXT.index("## CiA 301 / CiA 402")]
    lines = re.findall(r"cansend vcan0 ([0-9A-F]{3})#([0-9A-F]*)\s+# (.*)", block)
    assert len(lines) == 6
    arm = SimArm(load_scenario("lwa3-sinusoid"))
    arm.power_on(0)
    answers = []
    for k, (cob, data, _) in enumerate(lines):
        answers.append({f.cob_id: f.data for f in arm.handle(int(cob, 16), bytes.fromhex(data), k * 1_000_000)})
    sdo_expect = re.search(r"-> 583#([0-9A-F]{16})", lines[0][2]).group(1)
    assert answers[0][0x583] == bytes.fromhex(sdo_expect)
    assert arm.joints[2].store.get(0x6061) == 10
    assert {0x280 + j for j in range(1, 8)} <= set(answers[2])  # NMT start: the statusword TPDOs
    assert {0x180 + j for j in range(1, 8)} | {0x190} <= set(answers[4])  # SYNC: every TPDO1
    arm.handle(0x603, bytes.fromhex("2B40600007000000"), 6_000_000)
    arm.handle(0x603, bytes.fromhex("2B4060000F000000"), 6_000_000)
    assert arm.joints[2].state.value == "operation enabled"
    arm.handle(0x080, b"\x02", 7_000_000)  # the RPDO1 of the recipe is applied at the next SYNC
    assert arm.joints[2].store.get(0x2003) == 1000


def test_can_fd_profile_numbers():
    from drivers.budget import fd_frame_bits, largest_rate_hz
    from drivers.protocol.constants import FD_ARM_RPDO_COB_ID
    assert f"| CAN FD arm RPDO (`bus.fd: true`) | 0x{FD_ARM_RPDO_COB_ID:X} |" in TEXT
    assert (f"SYNC (1 byte) {' + '.join(map(str, fd_frame_bits(1)))}, TPDO (8 bytes) "
            f"{' + '.join(map(str, fd_frame_bits(8)))}, lwa3 arm RPDO (32 bytes) "
            f"{' + '.join(map(str, fd_frame_bits(32)))}") in " ".join(TEXT.split())
    from drivers.protocol.constants import FD_HUB_NODE_ID, tpdo_cob
    assert (f"| CAN FD arm TPDO (`bus.fd_arm_tpdo`) | 0x{tpdo_cob(1, FD_HUB_NODE_ID):X} (TPDO1 of the hub, 0x180 + "
            f"{FD_HUB_NODE_ID}) |") in TEXT
    assert f"| CAN FD arm hub (`bus.fd: true` with `bus.fd_arm_tpdo`, the default there) | {FD_HUB_NODE_ID} |" in TEXT
    for n in (3, 7):
        for hub in (True, False):
            b = arm_cycle_budget(n, 1_000_000, fd=True, fd_arm_tpdo=hub)
            assert f"{b.bits_worst:g} | {b.load_worst:.1%} |" in TEXT, (n, hub, b.bits_worst, b.load_worst)
    assert f"is 34 + {fd_frame_bits(64)[1]} bits" in " ".join(TEXT.split())
    text = " ".join(TEXT.split())
    r = lambda n, **kw: int(largest_rate_hz(n, fd=True, **kw))  # noqa: E731
    assert (f"lwa3 {r(7)} Hz, planar3 {r(3)} Hz (2 Mbit/s data: {r(7, data_bitrate_bps=2_000_000)} Hz, "
            f"{r(3, data_bitrate_bps=2_000_000)} Hz; 8 Mbit/s: {r(7, data_bitrate_bps=8_000_000)} Hz, "
            f"{r(3, data_bitrate_bps=8_000_000)} Hz), against 559 Hz and 1061 Hz packed on classic CAN, and "
            f"{r(7, fd_arm_tpdo=False)} Hz and {r(3, fd_arm_tpdo=False)} Hz on FD without the hub") in text
