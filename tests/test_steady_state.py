"""Nothing compiles, imports or grows once the cycles run, on either side.

A compile or a numba cache load is a pause of tens to hundreds of milliseconds (the first
call of a kernel; 258 ms of CPU on a slow machine), a lazy import one of milliseconds, and
memory that grows with the cycles ends a day-long run: none may fall after bring-up. Both
sides run in this one process (lock-step: the sim in the daemon's thread; real time: the
sim's runner in a thread beside the daemon), so one count covers the master, the
controller, the safety chain, the recorder's parent side, the nodes and the plant:
- numba: every acquisition of its compiler lock (a compile and a cache load both take it)
  after cycle 100;
- modules: ``sys.modules`` at cycle 100 against the last cycle;
- memory (lock-step: tracemalloc slows the process 2x), traced from cycle 100: what is
  alive at the end against what was at cycle ``GROWTH_FROM`` (the first thousands of cycles
  fill free lists and bounded buffers; from then on a leak of 8 bytes a cycle would show
  as 16 KB).
"""
from __future__ import annotations

import sys
import tracemalloc

import pytest
from numba.core import event as numba_event

from controller.daemon import StopFlag
from controller.launch import run as run_daemon
from logformat.recorder import Recorder
from drivers.bus import open_bus
from scenario import controller_view, load_scenario
from sim_target.arm import SimArm
from sim_target.inline import InlineSimBus
from sim_target.runner import SimRunner

WARM = 100
"""cycles after which nothing may compile or import"""
GROWTH_FROM, GROWTH_CYCLES = 1000, 2000
GROWTH_LIMIT = 12 * 1024
"""traced bytes alive at the end beyond those alive at cycle GROWTH_FROM"""


class _CompilerLock(numba_event.Listener):
    """Counts numba's compiler-lock acquisitions while ``on``."""

    def __init__(self) -> None:
        self.on = False
        self.count = 0

    def on_start(self, event) -> None:
        if self.on:
            self.count += 1

    def on_end(self, event) -> None:
        pass


def _run(name: str, lockstep: bool, cycles: int, overrides=(), *, trace: bool = False, tmp_path):
    scen = load_scenario(name, overrides)
    view = controller_view(scen)
    arm = SimArm(scen, lockstep=lockstep)
    runner = sim_bus = None
    if lockstep:
        bus = InlineSimBus(arm, channel=f"steady-{name}")
    else:
        sim_bus, bus = (open_bus(f"virtual:steady-rt-{name}", fd=scen.bus.fd) for _ in range(2))
        runner = SimRunner(sim_bus, arm).start()
    rec = Recorder(tmp_path / f"{name}.mcap", view.robot.dof, {}, blocking=lockstep)
    lock, seen = _CompilerLock(), {}

    def progress(k: int, missed: int) -> None:
        if k == WARM:
            lock.on = True
            seen["modules"] = set(sys.modules)
            if trace:
                tracemalloc.start()
        seen["last"] = k
        seen["modules_end"] = set(sys.modules)
        if trace and k >= GROWTH_FROM:
            seen.setdefault("alive_from", tracemalloc.get_traced_memory()[0])
            seen["alive_end"] = tracemalloc.get_traced_memory()[0]
    try:
        with numba_event.install_listener("numba:compiler_lock", lock):
            res = run_daemon(view, bus, rec, lockstep=lockstep, duration_s=cycles * scen.run.period_ns * 1e-9,
                             stop=StopFlag(), log=lambda *a: None, progress=progress)
    finally:
        if tracemalloc.is_tracing():
            tracemalloc.stop()
        bus.shutdown()
        rec.close()
        if runner is not None:
            runner.stop()
            sim_bus.shutdown()
    return res, lock.count, seen


@pytest.mark.parametrize("name, overrides", [("planar-friction", ()), ("lwa3-sinusoid", ()),
                                             ("lwa3-sinusoid", ("bus.packed_rpdo=true",)),
                                             ("lwa3-sinusoid", ("bus.fd=true",))],
                         ids=["planar", "lwa3", "lwa3-packed", "lwa3-fd"])
def test_lockstep_cycles_compile_import_and_keep_nothing(name, overrides, tmp_path):
    res, compiles, seen = _run(name, True, GROWTH_FROM + GROWTH_CYCLES, overrides, trace=True, tmp_path=tmp_path)
    assert res.exit_code == 0, res.reason
    assert seen["last"] == GROWTH_FROM + GROWTH_CYCLES - 1
    assert compiles == 0, f"numba compiled or loaded {compiles} kernels after cycle {WARM}"
    assert seen["modules_end"] - seen["modules"] == set(), "modules imported after the warm-up"
    grown = seen["alive_end"] - seen["alive_from"]
    assert grown < GROWTH_LIMIT, f"{grown} bytes more alive after {GROWTH_CYCLES} cycles from cycle {GROWTH_FROM}"


def test_realtime_cycles_compile_and_import_nothing_on_either_side(tmp_path):
    """Real time, the sim's runner in its own thread (its real-time path: the catch-up, the
    SYNC-driven advance) beside the daemon. What is counted is compiles and imports, not
    timing: the watchdogs are made long (2 s; the heartbeat consumer 5 s), so that a stall
    of the machine cannot end the run before the cycles it needs."""
    patient = ("bus.rpdo_timeout_ms=2000", "bus.sync_watchdog_ms=2000", "controller.safety.max_stale_ms=2000",
               "bus.heartbeat_consumer_ms=5000")
    res, compiles, seen = _run("lwa3-sinusoid", False, 700, patient, tmp_path=tmp_path)
    assert seen.get("last", 0) >= WARM + 200, f"the run ended at cycle {seen.get('last')}: {res.reason}"
    assert compiles == 0, f"numba compiled or loaded {compiles} kernels after cycle {WARM}"
    assert seen["modules_end"] - seen["modules"] == set(), "modules imported after the warm-up"


def test_the_compile_counter_sees_a_compile():
    """The probe itself, on this numba: a kernel compiled while it listens is counted."""
    import numba

    lock = _CompilerLock()
    lock.on = True
    with numba_event.install_listener("numba:compiler_lock", lock):
        numba.njit(lambda x: x + 1)(1)
    assert lock.count >= 1
