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
