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
    from hil.config import load_scenario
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
    for n in (3, 7):
        b = arm_cycle_budget(n, 1_000_000, fd=True)
        assert f"{b.bits_worst:g} | {b.load_worst:.1%} |" in TEXT, (n, b.bits_worst, b.load_worst)
    text = " ".join(TEXT.split())
    assert (f"lwa3 {int(largest_rate_hz(7, fd=True))} Hz, planar3 {int(largest_rate_hz(3, fd=True))} Hz (2 Mbit/s "
            f"data: {int(largest_rate_hz(7, fd=True, data_bitrate_bps=2_000_000))} Hz, "
            f"{int(largest_rate_hz(3, fd=True, data_bitrate_bps=2_000_000))} Hz; 8 Mbit/s: "
            f"{int(largest_rate_hz(7, fd=True, data_bitrate_bps=8_000_000))} Hz, "
            f"{int(largest_rate_hz(3, fd=True, data_bitrate_bps=8_000_000))} Hz)") in text
