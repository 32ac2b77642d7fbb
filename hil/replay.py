"""``hil replay RECORD --as arm|master``: one side of a recorded bus played against the
other side live, and the live side's frames compared with the record, cycle by cycle.

The record is a run's ``/can/frames`` (``hil run --record-frames``, ``bus.record_frames``)
or any python-can log (``can.LogReader``: .asc, .blf, .trc, .log candump, .csv, .mf4 with
asammdf), with its scenario (an MCAP's own, rebuilt from its ``sim_config``/``config``
metadata; a foreign log's ``--scenario``). Who sent a frame is read from its COB-ID (the
predefined connection set, ``drivers.protocol.constants.classify``): the master sends
NMT, SYNC, RPDOs, SDO requests and its heartbeat (0x77F); the arm's nodes EMCYs, TPDOs,
SDO answers, boot-ups and heartbeats. A cycle is the frames from one SYNC to the next
(cycle -1: bring-up, before the first SYNC).

- ``--as arm``: the record plays the arm into a live master and controller built from the
  scenario (``controller.launch.run``): each frame the master sends is matched to the
  record's by its cycle and place in the cycle, and the arm's frames that followed it in
  the record are its answers (the frames before the master's first one: the power-on).
  Compared: the master's frames (SYNC, RPDOs, NMT, SDO requests).
- ``--as master``: the record's master frames are played into a live simulated arm
  (``sim_target``), which answers; compared: the arm's frames.

Lock-step (the default for a lock-step record): frames strictly in order, the sim
integrating one period per SYNC; a replay against the same code answers bit for bit the
same, and a changed controller or plant (``--set``) shows the first cycle that differs.
Heartbeats other than boot-ups are time-driven even in lock-step (the producers run on
the wall clock, so the cycle they fall in is the machine's speed): they are played, not
compared. Real time: the frames go out at their recorded times and the live side runs
on the wall clock, so PDO values (sampled and computed on that clock) and the cycle a
frame falls in shift with the machine's load: only the timing-tolerant content is
compared (which frames each cycle carries, by COB-ID; a frame found one cycle early or
late is the machine's timing, counted apart; NMT, SDO, EMCY and boot-up frames bit for
bit, in order).
"""
from __future__ import annotations

import ast
import json
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import can
import yaml

from drivers.bus import UncheckedRecv, message_of, open_bus
from drivers.protocol.constants import COB_SYNC, FrameKind, MASTER_NODE_ID, classify
from drivers.slave.drive import EMCY_SYNC_LOST
from drivers.slave.node import EMCY_HEARTBEAT, EMCY_RPDO_TIMEOUT
from logformat.reader import MAGIC
from logformat.runinfo import RunInfo
from scenario import ConfigError, Override, Scenario, controller_view, flatten, load_scenario

SIDES = ("arm", "master")
"""what the record plays (``--as``)"""
MASTER_KINDS = frozenset({FrameKind.NMT, FrameKind.SYNC, FrameKind.RPDO1, FrameKind.RPDO2, FrameKind.RPDO3,
                          FrameKind.RPDO4, FrameKind.SDO_RX})
"""what the master sends (besides its heartbeat, 0x77F)"""
CYCLIC_KINDS = frozenset({FrameKind.SYNC, FrameKind.TPDO1, FrameKind.TPDO2, FrameKind.TPDO3, FrameKind.TPDO4,
                          FrameKind.RPDO1, FrameKind.RPDO2, FrameKind.RPDO3, FrameKind.RPDO4})
"""frames whose values are sampled or computed on the run's clock (real time: compared by COB-ID only)"""
WATCHDOG_EMCY = frozenset({EMCY_SYNC_LOST, EMCY_HEARTBEAT, EMCY_RPDO_TIMEOUT})
"""the EMCY codes of a node's watchdogs: in real time, the machine stalled past a watchdog"""
DRAIN_S = 5.0
"""real time, after the last recorded frame: how long the live arm's late answers are waited for at most [s]"""
NOT_SCENARIO_KEYS = frozenset({"name", "source", "description", "run.nric", "run.compensation", "run.lockstep",
                               "run.duration_s", "bus.record_frames", "controller.nric.enabled"})
"""keys of a log's configuration metadata not put back into the scenario: said by the run
itself, or set by ``hil run`` beside the file (--duration, --record-frames, --compensation;
a replay's length is the record's cycles, its compensation the record's ``run.compensation``)"""


class ReplayError(ValueError):
    """The record cannot be replayed (no such file, no frames, unknown format, another scenario)."""


@dataclass(frozen=True)
class RecFrame:
    t_ns: int
    """the frame's time on the record's clock [ns] (MCAP: the log's; a foreign log: since its first SYNC)"""
    cob: int
    data: bytes


@dataclass
class Record:
    path: Path
    frames: list[RecFrame]
    scenario: Scenario
    lockstep: bool
    """how the record was run (a foreign log: the scenario's run.mode)"""
    compensation: str
    complete: bool = True
    skipped: int = 0
    """frames of the log that are no CANopen frame of this bus (extended ids, remote and error frames)"""


def sender(cob: int) -> str | None:
    """``"master"``, ``"arm"`` or None (not a COB-ID of the predefined connection set)."""
    kind, node = classify(cob)
    if kind in MASTER_KINDS or (kind is FrameKind.HEARTBEAT and node == MASTER_NODE_ID):
        return "master"
    return None if kind is FrameKind.UNKNOWN else "arm"


def is_timed(cob: int, data: bytes) -> bool:
    """A heartbeat (not a boot-up, which answers a reset): sent on the producer's clock."""
    return classify(cob)[0] is FrameKind.HEARTBEAT and data != b"\x00"


# ------------------------------------------------------------------ reading the record
def load_record(path: str | Path, *, scenario: str | None = None, overrides=()) -> Record:
    """The record's frames and its scenario (``overrides``, ``--set``, on top of it)."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"replay: no such record: {path}")
    with path.open("rb") as fh:
        mcap = fh.read(len(MAGIC)) == MAGIC
    if mcap:
        from hil.export import read_frames
        msgs, metadata, complete = read_frames(path, what="replay")
        info = RunInfo.from_metadata(metadata)
        cfg = metadata.get("config", {})
        if scenario is not None:
            scen = load_scenario(scenario, overrides)
            if info.name and scen.name != info.name:
                raise ReplayError(f"replay: {path} is a log of scenario {info.name!r}, not of --scenario {scenario!r} "
                                  f"({scen.name!r}); leave --scenario out to replay it with its own")
        else:
            scen = _scenario_of(path, metadata, overrides)
        t0 = info.t0_monotonic_ns
        frames = [RecFrame(round(m.timestamp * 1e9) - t0, m.arbitration_id, bytes(m.data)) for m in msgs]
        lockstep = cfg.get("run.lockstep", str(scen.run.mode == "lockstep")) == "True"
        compensation = cfg.get("run.compensation") or ("nric" if scen.controller.nric.enabled else "none")
        rec = Record(path, frames, scen, lockstep, compensation, complete)
    else:
        rec = _foreign(path, scenario, overrides)
    _check_fits(rec)
    return rec


def _foreign(path: Path, scenario: str | None, overrides) -> Record:
    from can.io.player import MESSAGE_READERS
    reader = MESSAGE_READERS.get(path.suffix.lower())
    if reader is None:
        raise ReplayError(f"replay: {path}: unknown log format {path.suffix or '(no suffix)'!r}: expected an MCAP run "
                          f"log or a python-can log ({', '.join(sorted(MESSAGE_READERS))})")
    if scenario is None:
        raise ReplayError(f"replay: {path} is a {path.suffix} log, which does not say its scenario: give it with "
                          "--scenario NAME|PATH")
    scen = load_scenario(scenario, overrides)
    try:
        with reader(str(path)) as r:
            msgs = list(r)
    except ImportError as exc:
        raise ReplayError(f"replay: {path}: python-can needs another package for {path.suffix}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - each reader has its own ways of failing on a bad file
        raise ReplayError(f"replay: {path} cannot be read as {path.suffix} ({type(exc).__name__}: {exc})") from None
    good = [m for m in msgs if not (m.is_extended_id or m.is_remote_frame or m.is_error_frame)]
    sync_ts = next((m.timestamp for m in good if m.arbitration_id == COB_SYNC), good[0].timestamp if good else 0.0)
    frames = [RecFrame(round((m.timestamp - sync_ts) * 1e9), m.arbitration_id, bytes(m.data)) for m in good]
    compensation = "nric" if scen.controller.nric.enabled else "none"
    return Record(path, frames, scen, scen.run.mode == "lockstep", compensation, True, len(msgs) - len(good))


def _scenario_of(path: Path, metadata: dict, overrides) -> Scenario:
    """The scenario a run log ran: its file (by ``source``, else by name) with every key
    the log's metadata gives differently put back (the run's own ``--set``), then ``overrides``."""
    cfg = metadata.get("sim_config") or metadata.get("config")
    if not cfg or not cfg.get("name"):
        raise ReplayError(f"replay: {path} does not say its scenario (no config metadata with a name): give it with "
                          "--scenario NAME|PATH")
    src = cfg.get("source", "")
    base_name = src if src and Path(src).is_file() else cfg["name"]
    ovs = [o if isinstance(o, Override) else Override.parse(o) for o in overrides]
    try:
        base = flatten(load_scenario(base_name))
        own = [Override(k, _value(v), f"the log's {k}={v}") for k, v in cfg.items()
               if k not in NOT_SCENARIO_KEYS and k in base and base[k] != v]
        return load_scenario(base_name, [*own, *ovs])
    except ConfigError as exc:
        if exc.file in {o.origin for o in ovs}:  # the user's --set is at fault
            raise
        raise ReplayError(f"replay: {path}: its scenario {cfg['name']!r} cannot be rebuilt from its metadata ({exc}); "
                          "give it with --scenario NAME|PATH") from None


def _value(text: str):
    """A metadata value (``scenario.flatten``'s text) as the plain value it was: Python's
    literals first (``1e-05``, which YAML 1.1 reads as a string), YAML for the rest."""
    if text == "null":
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return yaml.safe_load(text)


def _check_fits(rec: Record) -> None:
    if not rec.frames:
        raise ReplayError(f"replay: {rec.path} holds no CAN frames to replay")
    s = rec.scenario
    nodes = {*s.robot.joint_ids, s.robot.ft_node_id} | ({s.bus.hub_node_id} if s.bus.hub_node_id is not None else set())
    heard = {classify(f.cob)[1] for f in rec.frames if sender(f.cob) == "arm"}
    unknown = sorted({f.cob for f in rec.frames if sender(f.cob) is None})
    if heard != nodes or unknown:
        ids = lambda ns: ", ".join(map(str, sorted(ns)))  # noqa: E731
        what = (f"frames of COB-IDs {', '.join(f'0x{c:03X}' for c in unknown[:8])} (no CANopen frame)" if unknown else
                f"frames of nodes {ids(heard)}")
        raise ReplayError(f"replay: {rec.path} is a log of another bus or scenario: it has {what}, scenario "
                          f"{s.name!r} has nodes {ids(nodes)}; give the scenario it ran with --scenario")
    if not any(f.cob == COB_SYNC for f in rec.frames):
        raise ReplayError(f"replay: {rec.path} has no SYNC (0x080): no cycle to replay")


def by_cycle(frames, side: str) -> dict[int, list[tuple[int, bytes]]]:
    """``side``'s frames per cycle (SYNC to SYNC; -1: before the first), heartbeats left out."""
    out: dict[int, list[tuple[int, bytes]]] = {-1: []}
    k = -1
    for f in frames:
        if f.cob == COB_SYNC:
            k += 1
            out[k] = []
        if sender(f.cob) == side and not is_timed(f.cob, f.data):
            out[k].append((f.cob, f.data))
    return out


# ------------------------------------------------------------------ the record as the arm
class ScriptedArm:
    """The record's arm frames as answers: the ``i``-th frame the master sends in cycle ``k``
    (heartbeats not counted) is answered with the arm frames that followed the record's
    ``i``-th master frame of cycle ``k``; a cycle's TPDOs answer its SYNC wherever the
    master read them (in real time a late one after its RPDOs). Keeps the master's frames
    as they came (``got``)."""

    def __init__(self, frames: list[RecFrame]):
        self.opening: list[RecFrame] = []
        self.answers: dict[tuple[int, int], list[RecFrame]] = {}
        key, k, i = None, -1, 0
        for f in frames:
            s = sender(f.cob)
            if s == "master" and not is_timed(f.cob, f.data):
                if f.cob == COB_SYNC:
                    k, i = k + 1, 0
                key, i = (k, i), i + 1
                self.answers[key] = []
            elif s == "arm":
                at = (k, 0) if k >= 0 and classify(f.cob)[0] in CYCLIC_KINDS else key
                (self.opening if at is None else self.answers[at]).append(f)
        self.got: list[RecFrame] = []
        self._k, self._i = -1, 0

    def answer(self, cob: int, data: bytes, t_ns: int) -> list[RecFrame]:
        self.got.append(RecFrame(t_ns, cob, data))
        if is_timed(cob, data):
            return []
        if cob == COB_SYNC:
            self._k, self._i = self._k + 1, 0
        key = (self._k, self._i)
        self._i += 1
        return self.answers.get(key, [])


class ScriptedArmBus(UncheckedRecv, can.BusABC):
    """Lock-step: a bus whose far end is the record's arm, answering in the sender's thread."""

    def __init__(self, script: ScriptedArm, fd: bool, **kwargs):
        self.script, self.fd = script, fd
        self.channel_info = "the record's arm"
        self._rx: deque[can.Message] = deque()
        super().__init__(channel="replay", **kwargs)
        self._queue(script.opening)

    def _queue(self, frames) -> None:
        self._rx.extend(message_of(f.cob, f.data, self.fd) for f in frames)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._queue(self.script.answer(msg.arbitration_id, bytes(msg.data), time.monotonic_ns()))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._rx and timeout:
            time.sleep(min(timeout, 0.001))  # nothing more will come: the record has no answer here
        return (self._rx.popleft(), False) if self._rx else (None, False)

    def shutdown(self) -> None:
        self._rx.clear()
        super().shutdown()


def _live_master(rec: Record, bus: can.BusABC, lockstep: bool, say) -> tuple[int, str]:
    from controller.daemon import StopFlag
    from controller.launch import run as run_daemon
    view = controller_view(rec.scenario)
    cycles = max(1, sum(f.cob == COB_SYNC for f in rec.frames) - 1)  # the clean stop's hold cycle is the last SYNC
    res = run_daemon(view, bus, None, lockstep=lockstep, nric=rec.compensation == "nric",
                     duration_s=cycles * view.run.period_ns * 1e-9, stop=StopFlag(), log=say,
                     compensation=rec.compensation)
    return res.exit_code, res.reason


def _as_arm_lockstep(rec: Record, say) -> tuple[list[RecFrame], str]:
    script = ScriptedArm(rec.frames)
    bus = ScriptedArmBus(script, rec.scenario.bus.fd)
    try:
        rc, reason = _live_master(rec, bus, True, say)
    finally:
        bus.shutdown()
    return script.got, "" if rc == 0 else f"the live master stopped: {reason}"


def _as_arm_realtime(rec: Record, say) -> tuple[list[RecFrame], str]:
    fd = rec.scenario.bus.fd
    channel = f"replay-{id(rec)}"
    arm_bus, master_bus = open_bus(f"virtual:{channel}", fd=fd), open_bus(f"virtual:{channel}", fd=fd)
    script = ScriptedArm(rec.frames)
    stop = threading.Event()

    def serve() -> None:
        for f in script.opening:
            arm_bus.send(message_of(f.cob, f.data, fd))
        while not stop.is_set():
            msg = arm_bus.recv(0.005)
            if msg is not None:
                for f in script.answer(msg.arbitration_id, bytes(msg.data), time.monotonic_ns()):
                    arm_bus.send(message_of(f.cob, f.data, fd))

    t = threading.Thread(target=serve, name="replay-arm", daemon=True)
    t.start()
    try:
        rc, reason = _live_master(rec, master_bus, False, say)
    finally:
        stop.set()
        t.join(2.0)
        master_bus.shutdown()
        arm_bus.shutdown()
    return script.got, "" if rc == 0 else f"the live master stopped: {reason}"


# ------------------------------------------------------------------ the record as the master
def _as_master_lockstep(rec: Record, say) -> tuple[list[RecFrame], str]:
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    now = [0]
    t_base = rec.frames[0].t_ns
    bus = InlineSimBus(SimArm(rec.scenario, lockstep=True), clock=lambda: now[0])  # the record's clock
    got: list[RecFrame] = []
    recv = bus.recv_unchecked
    try:
        for f in rec.frames:
            if sender(f.cob) != "master":
                continue
            now[0] = f.t_ns - t_base
            while (m := recv(0.0)) is not None:  # what is due before this frame (the power-on first)
                got.append(RecFrame(now[0], m.arbitration_id, bytes(m.data)))
            got.append(f)  # the cycles' SYNCs, to split the answers by
            bus.send(message_of(f.cob, f.data, rec.scenario.bus.fd))
        while (m := recv(0.0)) is not None:
            got.append(RecFrame(now[0], m.arbitration_id, bytes(m.data)))
    finally:
        bus.shutdown()
    return got, ""


def _as_master_realtime(rec: Record, say) -> tuple[list[RecFrame], str]:
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner
    fd = rec.scenario.bus.fd
    channel = f"replay-{id(rec)}"
    sim_bus, bus = open_bus(f"virtual:{channel}", fd=fd), open_bus(f"virtual:{channel}", fd=fd)
    runner = SimRunner(sim_bus, SimArm(rec.scenario, lockstep=False)).start()
    got: list[RecFrame] = []
    t_base, start = rec.frames[0].t_ns, time.monotonic_ns()
    def take(m) -> None:
        got.append(RecFrame(time.monotonic_ns() - start, m.arbitration_id, bytes(m.data)))

    try:
        for f in rec.frames:
            if sender(f.cob) != "master":
                continue
            due = start + f.t_ns - t_base
            while (left := due - time.monotonic_ns()) > 0:
                if (m := bus.recv(left * 1e-9)) is not None:
                    take(m)
            got.append(f)
            bus.send(message_of(f.cob, f.data, fd))
        # the answers still on their way (a loaded machine's sim lags): until the bus is quiet
        quiet_s, give_up = max(0.05, 10 * rec.scenario.run.period_ns * 1e-9), time.monotonic() + DRAIN_S
        while time.monotonic() < give_up and (m := bus.recv(quiet_s)) is not None:
            take(m)
    finally:
        runner.stop()
        bus.shutdown()
        sim_bus.shutdown()
    return got, ""


# ------------------------------------------------------------------ the comparison
@dataclass
class Comparison:
    cycles: int = 0
    """cycles compared (bring-up, before the first SYNC, counted as one)"""
    identical: int = 0
    first: int | None = None
    """the first differing cycle (-1: bring-up)"""
    expected: list[tuple[int, bytes]] = field(default_factory=list)
    got: list[tuple[int, bytes]] = field(default_factory=list)
    where: list[str] = field(default_factory=list)
    """the first differing frames, named by the DBC where it can"""
    watchdog_cycle: int | None = None
    """real time: the first cycle in which a live node's watchdog fired that did not in the
    record (its EMCY: the machine stalled past the watchdog; what differs from then on may
    be the machine's, not the code's)"""
    shifted: int = 0
    """real time: cycles off only by frames that came late or early (the machine's timing, not a difference)"""
    strict: bool = True

    @property
    def same(self) -> bool:
        return self.first is None


def compare(expected: dict[int, list], got: dict[int, list], *, strict: bool) -> Comparison:
    """Cycle by cycle. ``strict`` (lock-step): the frames bit for bit, in order. Otherwise
    (real time), timing-tolerant: the PDOs and SYNCs by COB-ID, each one's running count
    cycle by cycle: a count off that the later cycles make up is a frame that came late or
    early (the machine's timing: the cycle is ``shifted``), a count that stays off is a real
    difference from the cycle it went off; the other frames (NMT, SDO, EMCY, boot-ups) bit
    for bit in order over the whole run."""
    res = Comparison(strict=strict)
    ks = sorted(set(expected) | set(got))
    res.cycles = len(ks)
    if strict:
        diff = {k: (expected.get(k, []), got.get(k, [])) for k in ks if expected.get(k, []) != got.get(k, [])}
    else:
        diff = _real_differences(expected, got, ks)
        cyclic = lambda fs: Counter(c for c, _ in fs if classify(c)[0] in CYCLIC_KINDS)  # noqa: E731
        res.shifted = sum(1 for k in ks if k not in diff and cyclic(expected.get(k, [])) != cyclic(got.get(k, [])))
    res.identical = res.cycles - len(diff) - res.shifted
    if diff:
        res.first = min(diff)
        res.expected, res.got = diff[res.first]
    return res


def _real_differences(expected: dict[int, list], got: dict[int, list], ks: list[int]) -> dict[int, tuple[list, list]]:
    """Real time: cycle -> (expected, got) of the differences timing does not explain."""
    diff: dict[int, tuple[list, list]] = {}
    run: Counter = Counter()  # got - expected, per COB-ID, so far
    off_since: dict[int, int | None] = {}
    for k in ks:
        run.update(c for c, _ in got.get(k, []) if classify(c)[0] in CYCLIC_KINDS)
        run.subtract(c for c, _ in expected.get(k, []) if classify(c)[0] in CYCLIC_KINDS)
        for c in set(run) | set(off_since):
            if run[c] == 0:
                off_since[c] = None
            elif off_since.get(c) is None:
                off_since[c] = k
    for c, k in sorted(off_since.items()):
        if k is not None:  # off at the end: from k on
            e, g = diff.get(k, ([], []))
            diff[k] = (e + [(c, b"")] * max(0, -run[c]), g + [(c, b"")] * max(0, run[c]))
    rest = lambda d: [(k, c, b) for k in sorted(d) for c, b in d[k]  # noqa: E731
                      if classify(c)[0] not in CYCLIC_KINDS]
    e_rest, g_rest = rest(expected), rest(got)
    i = next((j for j, (a, b) in enumerate(zip(e_rest, g_rest)) if a[1:] != b[1:]), min(len(e_rest), len(g_rest)))
    if i < max(len(e_rest), len(g_rest)):
        k = (e_rest[i] if i < len(e_rest) else g_rest[i])[0]
        e, g = diff.get(k, ([], []))
        diff[k] = (e + [f[1:] for f in e_rest[i:i + 1]], g + [f[1:] for f in g_rest[i:i + 1]])
    return diff


def name_frames(scen: Scenario, expected, got) -> list[str]:
    """The first differing frames of a cycle as lines: id, data, and the DBC's message and
    the signals that differ (where the shipped DBC of the robot and profile knows the frame)."""
    db = _dbc(scen)
    lines = []
    for n, (e, g) in enumerate(zip([*expected, *[None] * (len(got) - len(expected))],
                                   [*got, *[None] * (len(expected) - len(got))])):
        if e == g:
            continue
        lines.append(f"frame {n}: expected {_frame_text(e)}, got {_frame_text(g)}{_signals(db, e, g)}")
        if len(lines) == 3:
            break
    return lines


def _frames_text(fs, most: int = 6) -> str:
    text = " ".join(map(_frame_text, fs[:most])) or "nothing"
    return text + (f" (+{len(fs) - most} more)" if len(fs) > most else "")


def _frame_text(f) -> str:
    if f is None:
        return "nothing"
    return f"0x{f[0]:03X}" + (f" #{f[1].hex().upper()}" if f[1] else "")


def _dbc(scen: Scenario):
    from drivers.protocol.dbc import DBC_DIR, load
    p = DBC_DIR / f"{scen.robot.model}{'_fd' if scen.bus.fd else ''}.dbc"
    try:
        return load(p)
    except Exception:  # noqa: BLE001 - the names are a help, the ids and bytes the result
        return None


def _signals(db, e, g) -> str:
    if db is None:
        return ""
    out = []
    for f in (e, g):
        if f is None:
            continue
        try:
            msg = db.get_message_by_frame_id(f[0])
        except KeyError:
            continue
        if msg.name not in out:
            out.append(msg.name)
    if not out:
        return ""
    if e is not None and g is not None and e[0] == g[0] and e[1] and g[1]:
        try:
            msg = db.get_message_by_frame_id(e[0])
            a, b = msg.decode(e[1], decode_choices=False), msg.decode(g[1], decode_choices=False)
        except Exception:  # noqa: BLE001 - a frame the DBC's layout does not fit: named, not decoded
            return f" ({out[0]})"
        diff = [f"{k} {a[k]:g} -> {b[k]:g}" for k in a if k in b and a[k] != b[k]]
        return f" ({out[0]}: {', '.join(diff)})" if diff else f" ({out[0]})"
    return f" ({' / '.join(out)})"


# ------------------------------------------------------------------ the command
@dataclass(frozen=True)
class ReplayResult:
    side: str
    """what the record played"""
    lockstep: bool
    comparison: Comparison
    live_problem: str
    """the live side's fault or stop reason ("" when it ran to the end)"""
    text: str

    @property
    def exit_code(self) -> int:
        return 0 if self.comparison.same else 1


def replay(record: str | Path, side: str, *, scenario: str | None = None, overrides=(), mode: str | None = None,
           say=lambda *a: None) -> ReplayResult:
    """Play ``side`` of ``record`` against the other side live and compare; ``mode``
    ``lockstep``/``realtime`` (default: how the record ran)."""
    if side not in SIDES:
        raise ReplayError(f"replay: --as {side!r}: expected one of {', '.join(SIDES)}")
    rec = load_record(record, scenario=scenario, overrides=overrides)
    loss = rec.scenario.bus.loss
    if loss.any:  # the record lacks the frames lost by design; neither side here knows which they were
        raise ReplayError(f"replay: {rec.path} runs with bus.loss (tpdo {loss.tpdo:g}, rpdo {loss.rpdo:g}): the "
                          "frames lost by design are missing from its record and replay does not draw them again, "
                          "so the live side would wait for them; expected a record without bus.loss "
                          "(or --set bus.loss.tpdo=0 --set bus.loss.rpdo=0 to compare against a lossless run)")
    lockstep = rec.lockstep if mode is None else mode == "lockstep"
    if rec.skipped:
        say(f"hil: replay: {rec.skipped} frames of {rec.path} skipped (extended ids, remote or error frames)")
    if not rec.complete:
        say(f"hil: replay: {rec.path} was cut short (a killed run): replayed as far as it goes")
    live = "master" if side == "arm" else "arm"
    runner = {("arm", True): _as_arm_lockstep, ("arm", False): _as_arm_realtime,
              ("master", True): _as_master_lockstep, ("master", False): _as_master_realtime}[side, lockstep]
    say(f"hil: replay: {rec.path} plays the {side} ({'lock-step' if lockstep else 'real time'}), "
        f"the live {live} answers")
    got, problem = runner(rec, say)
    expected, answered = by_cycle(rec.frames, live), by_cycle(got, live)
    cmp = compare(expected, answered, strict=lockstep)
    if not lockstep:
        cmp.watchdog_cycle = _watchdog_cycle(expected, answered)
    if not cmp.same:
        cmp.where = name_frames(rec.scenario, cmp.expected, cmp.got)
    return ReplayResult(side, lockstep, cmp, problem, _text(cmp, live, lockstep, problem))


def _watchdog_cycle(expected: dict[int, list], got: dict[int, list]) -> int | None:
    """The first cycle with a watchdog EMCY (``WATCHDOG_EMCY``) of the live side's that the record lacks."""
    def fired(d):
        return [(k, c, b[:2]) for k in sorted(d) for c, b in d[k]
                if classify(c)[0] is FrameKind.EMCY and len(b) >= 2 and int.from_bytes(b[:2], "little") in WATCHDOG_EMCY]
    recorded = {f[1:] for f in fired(expected)}
    return next((k for k, c, code in fired(got) if (c, code) not in recorded), None)


def _text(c: Comparison, live: str, lockstep: bool, problem: str) -> str:
    how = "bit for bit" if lockstep else "timing-tolerant: PDO and SYNC ids per cycle, the rest bit for bit"
    lines = [f"replay: {c.cycles} cycles compared ({how}), {c.identical} identical"
             + (f", {c.shifted} off only by frames that came late or early (the machine's timing, not a "
                f"difference)" if c.shifted else "")]
    if c.same:
        lines.append(f"replay: the live {live} answered the same as the record")
    else:
        where = "bring-up (before the first SYNC)" if c.first == -1 else f"cycle {c.first}"
        i = next((j for j, (e, g) in enumerate(zip(c.expected, c.got)) if e != g), min(len(c.expected), len(c.got)))
        lines.append(f"replay: the {live}'s frames first differ at {where}, from its frame {i}: expected "
                     f"{_frames_text(c.expected[i:])}; got {_frames_text(c.got[i:])}")
        lines += [f"replay:   {w}" for w in c.where]
    if c.watchdog_cycle is not None:
        lines.append(f"replay: a live node's watchdog fired at cycle {c.watchdog_cycle} (its EMCY; not in the record): "
                     "the machine stalled past it, so what differs from there on may be the machine's, not the code's")
    if problem:
        lines.append(f"replay: {problem}")
    return "\n".join(lines)


def as_json(r: ReplayResult) -> str:
    c = r.comparison
    return json.dumps({"as": r.side, "lockstep": r.lockstep, "cycles": c.cycles, "identical": c.identical,
                       "same": c.same, "first_differing_cycle": c.first,
                       "watchdog_cycle": c.watchdog_cycle, "shifted": c.shifted,
                       "expected": [[i, d.hex()] for i, d in c.expected], "got": [[i, d.hex()] for i, d in c.got],
                       "where": c.where, "live_problem": r.live_problem or None})
