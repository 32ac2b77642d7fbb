"""``hil run``: the sim target and the controller together, one merged log, a summary.

On an in-process virtual bus (``--bus auto`` without vcan0, or ``virtual:NAME``) in
lock-step the sim target is driven in the daemon's own thread (``sim_target.inline``: no
thread hand-over per frame), in real time it runs in a thread of this process; on
socketcan or udp_multicast both run as their own processes (``python -m sim_target``,
``python -m controller``). The sim's ``/sim/truth`` file is merged into the run's MCAP.
Ctrl-C or SIGTERM stops everything cleanly (the daemon's clean stop; the child processes
get the signal too and are waited for), and the log is finished; ``duration=math.inf``
(``--duration inf``) runs until then. With a ``split`` (``--split-size``/``--split-duration``)
the daemon's log and the sim's ``/sim/truth`` are written straight to rotated files
``OUT_00000.mcap``, ... and ``OUT.truth_00000.mcap``, ... (``logformat.split``; one run id,
so that ``hil inspect OUT*.mcap`` reads them as one run) instead of being merged at the end.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from drivers.budget import bus_cycle_budget, check_budget
from drivers.bus import open_bus, resolve_bus_spec
from scenario import COMPENSATIONS, controller_view, flatten, load_scenario, scenario_yaml

ROOT = Path(__file__).resolve().parent.parent

def check_compensation(name: str) -> str:
    """``name`` if it is one of DESIGN 3.5's compensations, else a ValueError that says
    which are (exit 2; ``hil run`` and ``hil sweep`` alike)."""
    if name not in COMPENSATIONS:
        raise ValueError(f"unknown compensation {name!r}: expected one of {', '.join(COMPENSATIONS)}")
    return name


@dataclasses.dataclass(frozen=True)
class RunOutcome:
    """What one run ended with: the exit code (0 done, 1 fault, 2 refused), the reason, the
    merged log (None if none was written) and the wall time [s]."""

    exit_code: int
    reason: str
    log: Path | None
    wall_s: float


def default_out(name: str, nric: bool, compensation: str | None = None) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    comp = compensation or ("nric" if nric else "none")
    tag = {"nric": "", "none": "-nonric"}.get(comp, f"-{comp}")
    return ROOT / "logs" / f"{stamp}-{Path(name).stem}{tag}.mcap"


def run(scenario: str, **kw) -> int:
    """``hil run`` as a function; the exit code (see :func:`run_outcome` for the arguments)."""
    return run_outcome(scenario, **kw).exit_code


def run_outcome(scenario: str, *, bus: str = "auto", duration: float | None = None, nric: bool | None = None,
                compensation: str | None = None, overrides=(), mode: str | None = None, out: str | None = None,
                force: bool = False, quiet: bool = False, controller=None, live: int | None = None,
                record_frames: bool = False, split=None) -> RunOutcome:
    """One ``hil run``. ``overrides``: ``--set KEY=VALUE`` strings or ``scenario.Override``
    (validated with the file); ``compensation`` one of COMPENSATIONS (``nric=False`` is
    ``none``; default: the scenario's ``controller.nric.enabled``). ``controller``: your own
    controller, a factory from the nominal model to a ``controller.api.Controller`` (see
    ``controller.launch.run``; docs/examples/joint_pd.py); it runs in this process, so it
    needs an in-process ``virtual:`` bus. ``duration``: [s], ``math.inf`` until SIGTERM/SIGINT.
    ``live``: a port for the live view (Foxglove WebSocket on localhost, served by the
    recorder process). ``record_frames``: log every raw CAN frame to ``/can/frames`` (``hil
    export`` writes them as candump/ASC/BLF/TRC). ``split``: a ``logformat.split.Split`` to
    rotate the logs."""
    # diagnostics and progress on stderr, results (the file written, the summary) on stdout
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=sys.stderr, flush=True))
    result = (lambda *a: None) if quiet else (lambda *a: print(*a, flush=True))
    scen = load_scenario(scenario, overrides)
    if duration is not None:
        if not duration > 0:
            raise ValueError(f"--duration must be > 0 s (inf: until SIGTERM/SIGINT), got {duration}")
        scen = dataclasses.replace(scen, run=dataclasses.replace(scen.run, duration_s=float(duration)))
    if record_frames:  # every raw frame to /can/frames (bus.record_frames in YAML)
        scen = dataclasses.replace(scen, bus=dataclasses.replace(scen.bus, record_frames=True))
    if nric is not None and compensation is not None and (compensation == "nric") != nric:
        raise ValueError(f"--no-nric contradicts --compensation {compensation} (--no-nric is --compensation none)")
    if compensation is None:
        compensation = ("nric" if nric else "none") if nric is not None else (
            "nric" if scen.controller.nric.enabled else "none")
    check_compensation(compensation)
    if controller is None:  # its parameters (e.g. friction_ff's nominal friction model) before anything starts
        from controller.baselines import controller_factory
        controller_factory(controller_view(scen).controller, compensation)
    nric = compensation == "nric"
    c = scen.controller
    scen = dataclasses.replace(scen, controller=dataclasses.replace(c, nric=dataclasses.replace(c.nric, enabled=nric)))
    lockstep = (mode or scen.run.mode) == "lockstep"
    spec, note = resolve_bus_spec(bus if bus != "auto" else scen.bus.spec, standalone=False)
    if note:
        say(f"hil: {note}")
    if scen.bus.loss.any and not (lockstep and spec.interface == "virtual"):
        raise ValueError(f"bus.loss is drawn on the in-process lock-step bus: expected lock-step on a virtual bus "
                         f"with it, got {'lock-step' if lockstep else 'real time'} on {spec} (or no bus.loss)")
    if controller is not None and spec.interface != "virtual":
        raise ValueError(f"an own controller runs in this process: it needs an in-process bus (virtual:NAME), "
                         f"not {spec}")
    verdict = check_budget(bus_cycle_budget(scen.bus, scen.robot.dof, scen.run.period_ns), force=force)
    if verdict.exit_code is not None:
        print(f"hil: {verdict.message}", file=sys.stderr)
        return RunOutcome(2, verdict.message, None, 0.0)
    say(f"hil: {verdict.message}")
    if live is not None:  # a port in use is bad input, found before anything starts
        from logformat.recorder import check_live_port
        try:
            check_live_port(live)
        except OSError as exc:
            raise ValueError(exc.strerror) from None
    out_path = Path(out) if out else default_out(scen.name, nric, compensation)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if duration == float("inf") and not (split is not None and split.active):
        say("hil: note: --duration inf without --split-size/--split-duration: one file per log, merged and "
            "analysed at the stop (its chunk index and the merge grow with the run); rotate for long runs")
    tmp = Path(tempfile.mkdtemp(prefix="hil-run-"))
    if spec.interface != "virtual":  # the overrides reach the processes as the resolved scenario file
        resolved = tmp / "scenario.yaml"
        resolved.write_text(scenario_yaml(scen))
        scen = dataclasses.replace(scen, source=str(resolved))
    t0 = time.monotonic()
    try:
        if split is not None and split.active:
            rc, reason = _split_run(scen, spec, lockstep, nric, out_path, split, say, result, controller, live,
                                    compensation)
            return RunOutcome(rc, reason, None, time.monotonic() - t0)
        ctl_log, truth_log = tmp / "controller.mcap", tmp / "truth.mcap"
        if spec.interface == "virtual":
            rc, reason = _in_process(scen, spec, lockstep, nric, ctl_log, truth_log, say, controller, live,
                                     compensation=compensation)
        else:
            rc = _processes(scen, spec, lockstep, nric, ctl_log, truth_log, say, live, compensation=compensation)
            reason = "done" if rc == 0 else f"the controller process exited {rc} (its reason is on stderr above)"
        wall = time.monotonic() - t0
        inputs = [p for p in (ctl_log, truth_log) if p.exists() and p.stat().st_size > 0]
        log = None
        if rc == 2:  # the run could not start (bus, config, log path): no log file of it
            say(f"hil: the run did not start: no log written to {out_path}")
        elif inputs:
            from logformat.reader import epoch_start_ns, merge
            # the sim's truth is in simulated time since the start: onto the controller log's wall clock
            t0 = epoch_start_ns(ctl_log) if ctl_log in inputs else None
            n = merge(out_path, *inputs, time_offset_ns={truth_log: t0})
            log = out_path
            result(f"hil: wrote {out_path} ({n} messages, {wall:.1f} s wall)")
            if not quiet:
                _summary(out_path, result)
        return RunOutcome(rc, reason, log, wall)
    finally:
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()


def truth_path(out: Path) -> Path:
    """Where a split run's ``/sim/truth`` parts go: ``OUT.truth_00000.mcap``, ..."""
    return out.with_name(f"{out.stem}.truth{out.suffix or '.mcap'}")


def _split_run(scen, spec, lockstep, nric, out_path: Path, split, say, result, controller, live,
               compensation: str = "nric") -> tuple[int, str]:
    """Both logs rotated straight into their parts (nothing merged at the end: a day's run
    is not copied once more)."""
    import uuid
    from logformat.split import run_files
    for p in (out_path, truth_path(out_path)):
        if run_files(p):
            raise ValueError(f"--out {out_path}: {run_files(p)[0]} exists; choose another --out or remove the old parts")
    run_id = uuid.uuid4().hex
    t0 = time.monotonic()
    if spec.interface == "virtual":
        rc, reason = _in_process(scen, spec, lockstep, nric, out_path, truth_path(out_path), say, controller, live,
                                 split=split, run_id=run_id, compensation=compensation)
    else:
        rc = _processes(scen, spec, lockstep, nric, out_path, truth_path(out_path), say, live, split=split,
                        run_id=run_id, compensation=compensation)
        reason = "done" if rc == 0 else f"the controller process exited {rc} (its reason is on stderr above)"
    parts = run_files(out_path) + run_files(truth_path(out_path))
    (result if parts else say)(f"hil: wrote {len(parts)} files {parts[0].name} .. {parts[-1].name} in {out_path.parent} "
        f"({time.monotonic() - t0:.1f} s wall); read them as one run: hil inspect "
        f"{out_path.with_name(out_path.stem)}*.mcap" if parts else "hil: no log written")
    return rc, reason


def _summary(path: Path, say) -> None:
    from hil.analysis import analyze
    from logformat.reader import read_log
    r = analyze(read_log(path))
    t = r.get("timing_us", {})
    say(f"hil: {r['cycles']} cycles, {r['duration_s']} s simulated, "
        f"{t.get('deadline_missed_cycles', 0)} cycles after missed deadlines; {r.get('bus_load', {}).get('text', '')}")
    imp = r.get("impedance") or {}
    for a, v in (imp.get("axes") or {}).items():
        if v.get("stuck"):
            say(f"hil:   {a}: {v['note']}")
            continue
        err = f" ({100 * v['k_error']:+.1f}%)" if v.get("k_error") is not None else ""
        say(f"hil:   {a}: identified k {v['k']:.1f} N/m vs desired {v['k_desired']:g}{err}, "
            f"d {v['d']:.1f} vs {v['d_desired']:g} N s/m")


def _progress_printer(say, period_s: float, duration_s: float, every_s: float = 1.0, tty: bool | None = None):
    """Progress on stderr with an ETA: a bar redrawn in place on a terminal, one plain line
    per simulated second otherwise (a pipe, a log file). Called after every cycle; only
    every ``every_s`` simulated seconds does it do more than a modulo."""
    every = max(1, round(every_s / period_s))
    endless = duration_s == float("inf")  # --duration inf: no end, so no bar and no ETA
    total = 0 if endless else max(1, round(duration_s / period_s))
    tty = sys.stderr.isatty() if tty is None else tty
    t_start = time.monotonic()

    def progress(k: int, missed: int) -> None:
        if k % every or not k:
            return
        if endless:
            say(f"hil: t = {k * period_s:6.1f} s simulated, {k} cycles, {missed} missed (until SIGTERM/SIGINT)")
            return
        elapsed = time.monotonic() - t_start
        eta = elapsed / k * max(0, total - k)
        text = f"t = {k * period_s:6.1f} / {duration_s:g} s simulated, {k} cycles, {missed} missed, ETA {eta:.0f} s"
        if tty:
            done = min(1.0, k / total)
            bar = "#" * round(30 * done) + "-" * (30 - round(30 * done))
            print(f"\rhil: [{bar}] {100 * done:3.0f}% {text}", end="", file=sys.stderr, flush=True)
            if k + every >= total:  # the last redraw: end the line
                print(file=sys.stderr, flush=True)
        else:
            say(f"hil: {text}")
    return progress


def _in_process(scen, spec, lockstep, nric, ctl_log, truth_log, say, controller=None, live=None, split=None,
                run_id=None, compensation: str = "nric") -> tuple[int, str]:
    from controller.daemon import StopFlag
    from controller.launch import run as run_daemon
    from logformat.recorder import Recorder
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    from sim_target.runner import SimRunner
    from logformat.truth import TruthWriter

    view = controller_view(scen)
    arm = SimArm(scen, lockstep=lockstep)
    arm.truth = TruthWriter(truth_log, flatten(scen), split=split, run_id=run_id, n_joints=scen.robot.dof,
                            blocking=lockstep)  # real time: never waits for its child (drops, counted)
    if lockstep:  # the sim in the daemon's thread, frames in order through InlineSimBus
        sim_bus, runner = None, None
        bus = InlineSimBus(arm, channel=spec.channel)
    else:
        sim_bus, bus = open_bus(spec, fd=scen.bus.fd), open_bus(spec, fd=scen.bus.fd)
        runner = SimRunner(sim_bus, arm).start()
    urdf = Path(view.robot.urdf_path)
    meta = flatten(view) | {"run.nric": str(nric), "run.compensation": compensation, "run.lockstep": str(lockstep)}
    rec = Recorder(ctl_log, view.robot.dof, meta,
                   {urdf.name: urdf.read_bytes()}, blocking=lockstep, frames=view.bus.record_frames, live_port=live,
                   split=split, run_id=run_id)
    stop = StopFlag()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        res = run_daemon(view, bus, rec, lockstep=lockstep, nric=nric, duration_s=scen.run.duration_s, stop=stop,
                         log=say, progress=_progress_printer(say, scen.run.period_ns * 1e-9, scen.run.duration_s),
                         controller=controller, compensation=None if controller is not None else compensation)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bus.shutdown()
        rec_ok = rec.close()
        if runner is not None:
            runner.stop()
            sim_bus.shutdown()
        dropped = arm.truth.dropped
        truth_ok = arm.truth.close()
        if dropped:
            say(f"hil: /sim/truth: {dropped} records dropped (its writer fell behind; the loop did not wait; "
                "the truth file's truth_writer metadata)")
    loss = getattr(bus, "frame_loss", None)  # lock-step: the inline bus's bus.loss (docs/RELIABILITY.md)
    if loss is not None:
        say(f"hil: frame loss (bus.loss): {loss.summary()} lost; {res.stale} stale TPDO uses by the master "
            "(the log's frame_loss and watchdogs metadata)")
    if res.exit_code == 0 and not (rec_ok and truth_ok):  # control finished, but a log is cut: not clean
        which = " and ".join(w for w, ok in (("the controller's log", rec_ok), ("the sim's truth", truth_ok)) if not ok)
        res.exit_code, res.reason = 1, (f"{which} did not finish cleanly (its writer failed or timed out; "
                                        "cut at its last complete chunk)")
    if res.exit_code:
        print(f"hil: fault: {res.reason}", file=sys.stderr)
    else:
        say(f"hil: done ({res.reason})")
    return res.exit_code, res.reason


def _split_args(split, run_id) -> list[str]:
    if split is None:
        return []
    return ((["--split-size", repr(split.max_bytes / 1e6)] if split.max_bytes else [])
            + (["--split-duration", repr(split.max_ns / 1e9)] if split.max_ns else []) + ["--run-id", run_id])


def _processes(scen, spec, lockstep, nric, ctl_log, truth_log, say, live=None, split=None, run_id=None,
               compensation: str = "nric") -> int:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    m = "--lockstep" if lockstep else "--realtime"
    src = scen.source
    sim = subprocess.Popen([sys.executable, "-m", "sim_target", "--robot", scen.robot.model, "--bus", str(spec),
                            "--scenario", src, m, "--out", str(truth_log), *_split_args(split, run_id)],
                           cwd=ROOT, env=env, stdout=sys.stderr)
    ctl_cmd = [sys.executable, "-m", "controller", "--scenario", src, "--bus", str(spec), "--out", str(ctl_log),
               "--duration", str(scen.run.duration_s), m, "--force", *_split_args(split, run_id)] \
        + ["--compensation", compensation] + ([] if live is None else ["--live", str(live)]) \
        + (["--record-frames"] if scen.bus.record_frames else [])
    # the daemon's own lines are diagnostics here: to our stderr, so that our stdout holds results only
    ctl = subprocess.Popen(ctl_cmd, cwd=ROOT, env=env, stdout=sys.stderr)
    interrupted = False
    # SIGTERM to hil run alone (a service manager, kill PID): the daemon's clean stop
    old_term = signal.signal(signal.SIGTERM, lambda *_: ctl.send_signal(signal.SIGTERM))
    try:
        while True:
            try:
                rc = ctl.wait()
                break
            except KeyboardInterrupt:  # the children got SIGINT too (same process group)
                interrupted = True
                ctl.send_signal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGTERM, old_term)
    sim.send_signal(signal.SIGTERM)
    try:
        sim.wait(30)
    except subprocess.TimeoutExpired:
        sim.kill()
        sim.wait()
    if interrupted and rc == 0:
        say("hil: interrupted: stopped cleanly")
    return rc
