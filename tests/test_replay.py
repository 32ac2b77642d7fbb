"""``hil replay``: a lock-step record replayed --as master and --as arm answers bit for bit
the same; a changed controller or plant (--set) shows its first differing cycle and exits
1; a python-can export of the record replays the same; bad inputs are refused with exit 2
and one line; the real-time comparison tells a frame that came late from one that is
missing. Real subprocesses and files, like the user runs them."""
from __future__ import annotations

import json

import pytest

from hil.replay import compare
from test_export import hil

RUN_SETS = ("--set", "world.forces.0.start_s=0", "--set", "world.forces.1.start_s=0", "--set", "run.tare_s=0.05")
"""the record's own overrides: the excitation from the start, so that the arm moves and the
controller's torques leave zero within the short run"""


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "run.mcap"
    r = hil("run", "planar-ideal", "--duration", "0.3", "--lockstep", "--record-frames", *RUN_SETS, "--out", str(out),
            "--bus", "virtual:replay")
    assert r.returncode == 0, r.stderr
    return out


def replay(*args):
    r = hil("replay", *args, "--json")
    return r, (json.loads(r.stdout) if r.stdout.strip() else None)


@pytest.mark.parametrize("side", ["master", "arm"])
def test_a_lockstep_record_replayed_against_the_same_code_answers_bit_for_bit(record, side):
    r, res = replay(str(record), "--as", side)
    assert r.returncode == 0, r.stderr
    # 300 cycles, the clean stop's hold cycle and bring-up: every one compared and identical
    assert res["lockstep"] is True and res["as"] == side
    assert res["cycles"] == res["identical"] == 302 and res["same"] is True
    assert res["first_differing_cycle"] is None and res["live_problem"] is None
    text = hil("replay", str(record), "--as", side)
    assert text.returncode == 0 and "302 cycles compared (bit for bit), 302 identical" in text.stdout
    assert f"plays the {side}" in text.stderr  # diagnostics on stderr, the result on stdout


def test_the_record_s_own_overrides_are_part_of_its_scenario(record):
    """Without --scenario the record's scenario is rebuilt with the --set it ran with; the
    shipped file alone (forces from 0.5 s) makes the arm answer otherwise once it moves."""
    r, res = replay(str(record), "--as", "master", "--scenario", "planar-ideal")
    assert r.returncode == 1 and res["first_differing_cycle"] > 0


def test_a_changed_controller_shows_its_first_differing_cycle_and_exits_1(record):
    r, res = replay(str(record), "--as", "arm", "--set", "controller.impedance.stiffness=[60.0, 1000.0]")
    assert r.returncode == 1, r.stderr
    k = res["first_differing_cycle"]
    assert k > 0 and res["same"] is False
    assert res["identical"] >= k + 1  # bring-up and the cycles before k answered the same
    assert res["expected"][0] == res["got"][0] == [0x080, f"{(k + 1) % 240:02x}"]  # the same SYNC, counter k + 1
    diff = [(e, g) for e, g in zip(res["expected"], res["got"]) if e != g]
    assert diff and all(0x201 <= e[0] <= 0x203 and e[0] == g[0] for e, g in diff)  # an RPDO's torque
    assert "RPDO1: TargetTorque" in res["where"][0]
    text = hil("replay", str(record), "--as", "arm", "--set", "controller.impedance.stiffness=[60.0, 1000.0]")
    assert text.returncode == 1 and f"first differ at cycle {k}, from its frame 1" in text.stdout


def test_a_changed_plant_shows_where_the_arm_answers_otherwise(record):
    r, res = replay(str(record), "--as", "master", "--set", "plant.mass_scale=1.2")
    assert r.returncode == 1, r.stderr
    assert res["first_differing_cycle"] > 0
    diff = [(e, g) for e, g in zip(res["expected"], res["got"]) if e != g]
    assert diff and all(0x181 <= e[0] <= 0x183 and e[0] == g[0] for e, g in diff)  # a joint's TPDO1
    assert "TPDO1: PositionActualValue" in res["where"][0]


@pytest.mark.parametrize("fmt,suffix", [("candump", ".log"), ("asc", ".asc"), ("blf", ".blf"), ("trc", ".trc")])
def test_an_exported_record_replays_the_same_through_python_can(record, tmp_path, fmt, suffix):
    out = tmp_path / f"frames{suffix}"
    assert hil("export", str(record), "--format", fmt, "--out", str(out)).returncode == 0
    sides = ("master", "arm") if fmt == "candump" else ("master",)
    for side in sides:
        r, res = replay(str(out), "--as", side, "--scenario", "planar-ideal", *RUN_SETS)
        assert r.returncode == 0, r.stderr
        assert res["cycles"] == res["identical"] == 302


def test_bad_inputs_are_refused_with_exit_2_and_one_line(record, tmp_path):
    def refused(*args):
        r = hil("replay", *args)
        assert r.returncode == 2 and r.stdout == "", r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, r.stderr
        return lines[0]

    plain = tmp_path / "plain.mcap"
    assert hil("run", "planar-ideal", "--duration", "0.05", "--lockstep", "--out", str(plain),
               "--bus", "virtual:plain").returncode == 0
    line = refused(str(plain), "--as", "arm")
    assert "no /can/frames" in line and "record_frames off" in line and "--record-frames" in line
    assert "no such record" in refused(str(tmp_path / "missing.mcap"), "--as", "arm")
    odd = tmp_path / "frames.xyz"
    odd.write_text("(1.0) can0 080#01\n")
    line = refused(str(odd), "--as", "master", "--scenario", "planar-ideal")
    assert "unknown log format '.xyz'" in line and ".asc" in line and ".blf" in line
    log = tmp_path / "frames.log"
    assert hil("export", str(record), "--format", "candump", "--out", str(log)).returncode == 0
    assert "give it with --scenario" in refused(str(log), "--as", "master")
    line = refused(str(log), "--as", "master", "--scenario", "lwa3-sinusoid")
    assert "another bus or scenario" in line and "nodes 1, 2, 3, 16" in line and "1, 2, 3, 4, 5, 6, 7, 16" in line
    line = refused(str(record), "--as", "arm", "--scenario", "lwa3-sinusoid")
    assert "a log of scenario 'planar-ideal'" in line
    assert "unknown key" in refused(str(record), "--as", "arm", "--set", "controller.impedance.stiffnes=[1, 2]")
    r = hil("replay", str(record), "--as", "both")
    assert r.returncode == 2 and "invalid choice" in r.stderr
    lossy = tmp_path / "lossy.mcap"  # frames lost by design are not in the record: refused, naming bus.loss
    assert hil("run", "planar-ideal", "--duration", "0.05", "--lockstep", "--record-frames", "--set",
               "bus.loss.tpdo=0.2", "--out", str(lossy), "--bus", "virtual:lossy").returncode == 0
    line = refused(str(lossy), "--as", "arm")
    assert "bus.loss (tpdo 0.2, rpdo 0)" in line and "expected a record without bus.loss" in line
    assert "bus.loss" in refused(str(record), "--as", "master", "--set", "bus.loss.rpdo=0.1")


S, T1, T2, R1 = (0x080, b"\x01"), (0x181, b"\x00" * 8), (0x182, b"\x00" * 8), (0x201, b"\x0f\x00\x00\x00")
SDO = (0x581, bytes.fromhex("4300100092010200"))


def test_real_time_comparison_tells_a_late_frame_from_a_missing_one():
    """Real time: PDO values are the wall clock's and a stalled machine delivers an answer
    after the next SYNC; a frame that a later cycle makes up is timing, one that never comes
    is a difference, from the cycle it went missing."""
    record = {-1: [SDO], 0: [S, T1, T2], 1: [S, T1, T2], 2: [S, T1, T2]}
    late = {-1: [SDO], 0: [S, T1], 1: [S, T2, T1, T2], 2: [S, T1, T2]}
    res = compare(record, late, strict=False)
    assert res.same and res.cycles == 4 and res.shifted == 2 and res.identical == 2
    other_values = {k: [(c, b"\xff" * len(d)) if c != 0x581 else (c, d) for c, d in v] for k, v in record.items()}
    assert compare(record, other_values, strict=False).same  # values are not compared in real time
    assert not compare(record, other_values, strict=True).same  # lock-step: bit for bit
    missing = {-1: [SDO], 0: [S, T1, T2], 1: [S, T1], 2: [S, T1]}
    res = compare(record, missing, strict=False)
    assert res.first == 1 and res.expected == [(0x182, b"")] * 2 and res.got == []  # two missing from cycle 1 on
    sdo = {**record, -1: [(0x581, bytes.fromhex("4300100092010300"))]}
    res = compare(record, sdo, strict=False)  # NMT, SDO, EMCY: bit for bit in real time too
    assert res.first == -1 and res.expected == [SDO]
    res = compare({0: [S, R1]}, {0: [S, R1], 1: [S, R1]}, strict=True)
    assert res.first == 1 and res.identical == 1 and res.expected == [] and res.got == [S, R1]
