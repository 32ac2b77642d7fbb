"""``hil replay --realtime``: the recorded master frames at their recorded times into a
live sim arm on the wall clock, compared timing-tolerant; alone on the machine (conftest's
SERIAL_FILES). A difference is allowed only after a live node's watchdog fired that did
not in the record (the replay says so: the machine stalled past it); before that, and
without one, the arm answers as recorded. A lock-step record replayed --as arm in real
time differs where the modes differ by design: the master writes the joints' RPDO
watchdogs on in real time, off in lock-step."""
from __future__ import annotations

from test_export import hil
from test_replay import record, replay  # noqa: F401 (record: the module's fixture)


def test_real_time_replay_as_master_answers_the_same_unless_the_machine_stalled(record):  # noqa: F811
    r, res = replay(str(record), "--as", "master", "--realtime")
    assert r.returncode in (0, 1), r.stderr
    assert res["lockstep"] is False and res["cycles"] == 302
    if res["same"]:
        assert r.returncode == 0 and res["identical"] + res["shifted"] == 302
    else:  # only the machine's: a watchdog fired, and nothing differed before it
        assert res["watchdog_cycle"] is not None and res["first_differing_cycle"] >= res["watchdog_cycle"], res
        assert "the machine stalled past it" in hil("replay", str(record), "--as", "master", "--realtime").stdout


def test_a_lockstep_record_as_arm_in_real_time_differs_where_the_modes_do(record):  # noqa: F811
    r, res = replay(str(record), "--as", "arm", "--realtime")
    assert r.returncode == 1, r.stderr
    assert res["first_differing_cycle"] == -1  # bring-up
    diff = [(e, g) for e, g in zip(res["expected"], res["got"]) if e != g][0]
    # SDO download of 0x1400 sub 5, the RPDO event timer: 0 in lock-step, the scenario's 20 ms in real time
    assert diff == ([0x601, "2b00140500000000"], [0x601, "2b00140514000000"]), res
