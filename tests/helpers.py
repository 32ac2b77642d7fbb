"""Helpers shared by the tests: process lifecycles, a captured exchange with the sim target
on vcan0, and a master driver against frames the test plays itself."""
from __future__ import annotations

import itertools
import os
import signal
import subprocess
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import can
import numpy as np

from drivers.protocol import codec as c
from drivers.bus import open_bus
from drivers.master.driver import ArmDriver

ROOT = Path(__file__).resolve().parent.parent
_ids = itertools.count()


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 60.0) -> None:
    """Signal a process and wait for it; kill it if it does not exit in ``timeout``."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextmanager
def vcan_run(python_exe: str, scenario: str, robot: str, out: Path, extra: tuple[str, ...] = ()):
    """Sim target and controller daemon (lock-step) as two processes on vcan0; yields the
    daemon's Popen once it reported "operation enabled". The sim is stopped on exit and the
    daemon killed if it is still running."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    sim = subprocess.Popen([python_exe, "-m", "sim_target", "--robot", robot, "--bus", "socketcan:vcan0",
                            "--scenario", scenario, "--lockstep"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctl = subprocess.Popen([python_exe, "-m", "controller", "--scenario", scenario, "--bus",
                            "socketcan:vcan0", "--out", str(out), "--duration", "600", "--lockstep", *extra],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in ctl.stdout:
            if "operation enabled" in line:
                break
        yield ctl
    finally:
        if ctl.poll() is None:
            ctl.kill()
        stop(sim)


@dataclass
class CapturedCycles:
    """What :func:`captured_cycles` leaves: the driver after its clean stop, the torques it
    sent every cycle, and the sim target's exit code and stderr."""

    drv: ArmDriver
    tau: np.ndarray
    sim_returncode: int
    sim_stderr: str


def captured_cycles(python_exe: str, cap: Path, sim_args: list[str], n_cycles: int,
                    torques: "np.ndarray | Callable[[ArmDriver], np.ndarray]", *, fd: bool = False,
                    **driver_kw) -> CapturedCycles:
    """On vcan0 (the guest): ``candump -L vcan0`` into ``cap``, ``python -m sim_target
    SIM_ARGS`` as its own process, and ArmDriver (lwa3: joints 1..7, F/T 16, lock-step;
    ``driver_kw`` on top) in this one on socketcan:vcan0 (``fd``: the CAN FD profile):
    bring-up, ``n_cycles`` of SYNC, collect (none missing) and ``torques`` (or
    ``torques(drv)`` after bring-up), the clean stop (no problem); then all stopped."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with cap.open("w") as out:
        dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=out, stderr=subprocess.PIPE)
        sim = subprocess.Popen([python_exe, "-m", "sim_target", *sim_args], cwd=ROOT, env=env,
                               stderr=subprocess.PIPE, text=True)
        bus = open_bus("socketcan:vcan0", fd=fd)
        try:
            drv = ArmDriver(bus, range(1, 8), 16, **(dict(lockstep=True, boot_timeout_s=120, sdo_timeout_s=5.0, fd=fd)
                                                    | driver_kw))
            drv.bring_up()
            tau = np.asarray(torques(drv) if callable(torques) else torques)
            for _ in range(n_cycles):
                drv.sync()
                st = drv.collect()
                assert not st.missing
                drv.send_torques(tau)
            assert drv.shutdown() == []
            time.sleep(0.5)
        finally:
            bus.shutdown()
            stop(sim)
            dump.send_signal(signal.SIGINT)
            dump.wait(10)
    return CapturedCycles(drv, tau, sim.returncode, sim.stderr.read())


class CycleClock:
    """The driver's clock for a test that plays the cycles faster than real time: cycle k
    (counted by :meth:`next_cycle`) starts at k periods, and within a cycle the clock runs
    in real time (the receive deadline is waited for), so that the driver's times (the
    stale-TPDO time) see the cycles at their nominal period. ``cap_ns``: within a cycle the
    clock stops there, so that a stall of the test's process inside a cycle cannot move its
    times past what the test meant (a receive deadline just under the cap is still reached)."""

    def __init__(self, period_ns: int, cap_ns: int | None = None):
        self.period_ns = period_ns
        self.cap_ns = cap_ns if cap_ns is not None else period_ns
        self.k = 0
        self._t_cycle = time.monotonic_ns()

    def __call__(self) -> int:
        return self.k * self.period_ns + min(time.monotonic_ns() - self._t_cycle, self.cap_ns)

    def next_cycle(self) -> None:
        self.k += 1
        self._t_cycle = time.monotonic_ns()


def driver_pair(**kw) -> tuple[ArmDriver, can.BusABC, can.BusABC]:
    """(driver of joints 1 and 2 in real time, its bus, the bus the test plays the nodes on),
    past the start-up watchdog of cycle 0. The driver's clock is a :class:`CycleClock`
    (``drv.clock.next_cycle()`` before each SYNC); a stale-TPDO time of 1.5 periods lets a
    node's TPDO be missing in at most 2 consecutive cycles (from the first unanswered SYNC,
    the second miss is 1 period and a receive deadline later, the third 2 periods). The clock
    stops 1 ms past the receive deadline within a cycle: a stall of the test cannot turn a
    second miss into a third. ``kw`` overrides the driver's arguments."""
    ch = f"virtual:helpers-{next(_ids)}"
    master, node = open_bus(ch), open_bus(ch)
    args = dict(period_ns=10_000_000, lockstep=False, rx_deadline_ns=1_000_000, max_stale_ms=15.0) | kw
    clock = CycleClock(args["period_ns"], cap_ns=min(args["rx_deadline_ns"] + 1_000_000, args["period_ns"]))
    drv = ArmDriver(master, [1, 2], ft_id=None, clock=clock, **args)
    drv.exchange._cycle = 5
    return drv, master, node


def send_tpdo(node: can.BusABC, nid: int, q: float, data: bytes | None = None) -> None:
    """A joint TPDO1 of node ``nid`` at position ``q`` [rad] (or these raw ``data`` bytes)."""
    node.send(can.Message(arbitration_id=0x180 + nid, is_extended_id=False,
                          data=data if data is not None else c.encode_joint_tpdo1(q, 0.0, 0.0, 0.01)))


def send_hub_tpdo(node: can.BusABC, qs, hub_id: int = 32, scales=None, status: int | None = None) -> None:
    """The CAN FD arm hub's TPDO (its TPDO1, 0x180 + ``hub_id``) with the joints at
    positions ``qs`` [rad] (velocity and torque 0) and joint sample status ``status``
    (default: every joint fresh), as an FD frame with bit-rate switch."""
    scales = scales if scales is not None else [0.01] * len(qs)
    node.send(can.Message(arbitration_id=0x180 + hub_id, is_extended_id=False, is_fd=True, bitrate_switch=True,
                          data=c.encode_fd_arm_tpdo(qs, [0.0] * len(qs), [0.0] * len(qs), scales, status=status)))


def map_in_spawned_workers(fn: Callable, jobs: list, workers: int = 2) -> list:
    """``fn`` over ``jobs`` in ``workers`` spawned processes (no fork of the test process: it
    holds numba's and mcap's threads), each importing this checkout's code; the results in
    job order. ``fn`` must be importable by the workers (a module-level function of a test
    module)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    env_before = os.environ.get("PYTHONPATH")
    root = str(Path(__file__).resolve().parents[1])
    os.environ["PYTHONPATH"] = root + (os.pathsep + env_before if env_before else "")
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            return list(pool.map(fn, jobs))
    finally:
        if env_before is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = env_before


def is_heartbeat(cob_id: int) -> bool:
    """A node's or the master's heartbeat (0x701..0x77F): produced every heartbeat time of
    *wall* time, so it falls into whichever cycles a machine's speed puts it in."""
    return 0x701 <= cob_id <= 0x77F


def fd_heartbeat_load(log, duration_s: float, bitrate_bps: float = 1e6, data_bitrate_bps: float = 5e6
                      ) -> tuple[int, float]:
    """(heartbeats in the cyclic phase of ``log``'s /can/frames, their share of the CAN FD bus
    over ``duration_s`` [s]): each a 1-byte FD frame; what a lock-step run's load per
    simulated second has on top of the model's, however fast the machine ran it."""
    from drivers.budget import frame_time_ns
    n = sum(1 for _, m in log.messages["/can/frames"] if m["cycle"] >= 0 and is_heartbeat(m["id"]))
    return n, n * frame_time_ns(1, bitrate_bps, data_bitrate_bps) * 1e-9 / duration_s


class EventsOnly:
    """A recorder for a run of the control loop that keeps its events ((cycle, level, text))
    and metadata only, for tests that judge what the run said."""
    failed = False

    def __init__(self):
        self.events, self.meta = [], {}

    def event(self, k, t, level, text):
        self.events.append((k, level, text))

    def metadata(self, name, values):
        self.meta[name] = values

    def record(self, *a):
        pass

    def frame(self, *a):
        pass


def set_refusal(scenario: str, text: str, path: str) -> str:
    """The error of ``--set text`` on ``scenario``, asserted to be a ConfigError that starts
    with the override and the key path it names (``--set TEXT: PATH: ...``)."""
    import pytest
    from scenario import ConfigError, load_scenario
    with pytest.raises(ConfigError) as e:
        load_scenario(scenario, [text])
    msg = str(e.value)
    assert msg.startswith(f"--set {text}: {path}: "), msg
    return msg

