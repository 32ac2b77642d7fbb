"""python -m controller --scenario S --bus SPEC --out PATH [--no-nric] [--compensation {nric,none,dob,friction_ff}] [--duration S|inf] [--lockstep|--realtime] [--force] [--summary PATH] [--split-size MB] [--split-duration S]

The controller daemon. ``--duration inf`` runs until SIGTERM/SIGINT (a service);
``--split-size``/``--split-duration`` rotate the log into complete MCAP files
``STEM_00000.mcap``, ``STEM_00001.mcap``, ... (``logformat.split``). Exit codes: 0 done
(duration reached, or SIGTERM/SIGINT: clean
stop), 2 bad input (config, arguments, bus, budget, log path), 1 runtime fault (node lost,
EMCY, limit breach), with a one-line reason on stderr. ``--summary PATH``: the run's
result as one JSON object (``SUMMARY_KEYS``), for programs (``hil jitter``) instead of
parsing stdout.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from scenario import COMPENSATIONS  # the schema leaf: light, no numpy


SUMMARY_KEYS = ("exit_code", "reason", "cycles", "missed", "stale", "saturated", "rate_limited", "dropped_records",
                "timing", "timing_hist", "bus_load")
"""what ``--summary`` writes: the fields of ``controller.daemon.RunResult`` of those names"""


LIVE_PORT = 8765
"""the live view's default port (Foxglove's default for a WebSocket connection)"""


class _NoLog(Exception):
    pass


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m controller", description="lwa3-hil controller daemon")
    ap.add_argument("--scenario", required=True, help="scenario name or YAML path")
    ap.add_argument("--bus", required=True, help="INTERFACE:CHANNEL or auto (a standalone process needs a real bus)")
    ap.add_argument("--out", help="MCAP log to write (required unless --no-log)")
    ap.add_argument("--no-log", action="store_true", help="run without the recorder (timing baseline)")
    ap.add_argument("--no-nric", action="store_true", help="impedance control alone (tau = tau_c on the real state); "
                                                           "= --compensation none")
    ap.add_argument("--compensation", choices=COMPENSATIONS,
                    help="nric (default: the scenario's controller.nric.enabled), none, dob (joint-space disturbance "
                         "observer) or friction_ff (nominal friction feedforward), all with the same impedance law")
    ap.add_argument("--duration", type=float, help="run length [s] (default: the scenario's; inf: until SIGTERM/SIGINT)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true",
                      help="no sleeping: the next SYNC as soon as the cycle is done (the sim integrates one period per SYNC)")
    mode.add_argument("--realtime", action="store_true", help="the loop runs on the wall clock at the scenario's rate")
    ap.add_argument("--force", action="store_true", help="run even if the bus budget exceeds 100%%")
    ap.add_argument("--no-rt", action="store_true",
                    help="real-time mode without SCHED_FIFO/affinity/mlockall (for shared machines)")
    ap.add_argument("--record-frames", action="store_true", help="log every raw CAN frame to /can/frames")
    ap.add_argument("--no-record-own", action="store_true",
                    help="log only the measured state, wrench and timing (not the controller's own messages)")
    ap.add_argument("--live", nargs="?", type=int, const=LIVE_PORT, metavar="PORT",
                    help=f"serve the log's channels live over the Foxglove WebSocket protocol on 127.0.0.1:PORT "
                         f"(default {LIVE_PORT}), decimated to 50 Hz, from the recorder process")
    ap.add_argument("--split-size", type=float, metavar="MB",
                    help="rotate the log: a new complete MCAP file after MB megabytes (10^6 bytes)")
    ap.add_argument("--split-duration", type=float, metavar="S",
                    help="rotate the log: a new complete MCAP file every S seconds of log time")
    ap.add_argument("--run-id", metavar="ID",
                    help="the run id every split part carries (hil run passes the one the sim's truth parts share)")
    ap.add_argument("--summary", metavar="PATH",
                    help="write the run's result as one JSON object: " + ", ".join(SUMMARY_KEYS))
    return ap


def main(argv: list[str] | None = None) -> int:
    # one line at a time to whoever reads our stdout (an orchestrator waits for "operation
    # enabled"): a pipe is otherwise block-buffered unless PYTHONUNBUFFERED is set
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)
    ap = build_parser()
    args = ap.parse_args(argv)
    if not args.out and not args.no_log:
        ap.error("--out PATH is required (or --no-log)")
    if args.live is not None and args.no_log:
        ap.error("--live needs the log: the recorder process serves it (drop --no-log)")
    if args.no_nric and args.compensation not in (None, "none"):
        ap.error(f"--no-nric is --compensation none: not with --compensation {args.compensation}")
    comp = args.compensation or ("none" if args.no_nric else "nric")

    from logformat.split import Split
    try:
        split = Split.from_cli(args.split_size, args.split_duration)
    except ValueError as exc:
        ap.error(str(exc))  # exit 2, one line
    if split is not None and args.no_log:
        ap.error("--split-size/--split-duration rotate the log: not with --no-log")

    from drivers.budget import bus_cycle_budget, check_budget
    from drivers.bus import open_bus, resolve_bus_spec
    from drivers.errors import BusError, BusSpecError
    from scenario import ConfigError, controller_view, flatten, load_scenario

    try:
        view = controller_view(load_scenario(args.scenario))  # plant and world dropped here
        if args.record_frames:
            import dataclasses
            view = dataclasses.replace(view, bus=dataclasses.replace(view.bus, record_frames=True))
        if args.duration is not None and not (args.duration > 0):
            raise ConfigError(f"--duration must be > 0 s (inf: until SIGTERM/SIGINT), got {args.duration}")
        spec, _ = resolve_bus_spec(args.bus, standalone=True)
        from controller.baselines import controller_factory
        controller_factory(view.controller, comp)  # a baseline's missing parameters: bad input, exit 2
    except (ConfigError, BusSpecError, ValueError) as exc:
        print(f"controller: {exc}", file=sys.stderr)
        return 2
    verdict = check_budget(bus_cycle_budget(view.bus, view.robot.dof, view.run.period_ns), force=args.force)
    if verdict.exit_code is not None:
        print(f"controller: {verdict.message}", file=sys.stderr)
        return 2
    print(f"controller: {verdict.message}", flush=True)
    lockstep = args.lockstep or (not args.realtime and view.run.mode == "lockstep")
    if not lockstep and not args.no_rt:
        from realtime import check_env
        try:
            check_env()
        except ValueError as exc:
            print(f"controller: {exc}", file=sys.stderr)
            return 2
    duration = args.duration if args.duration is not None else view.run.duration_s
    if duration == float("inf") and split is None and not args.no_log:
        # the one thing that still grows: the MCAP writer's index of the file's chunks (the
        # file's summary needs it), about 16 MiB per hour at 1 kHz (docs/BENCHMARKS.md)
        print("controller: note: --duration inf writes one file whose chunk index grows with it; "
              "--split-duration/--split-size rotate it (bounded memory, complete files)", flush=True)

    from controller.daemon import describe_bus_load, install_signal_handlers
    from controller.launch import run
    from logformat.recorder import Recorder, RecorderError, check_log_path
    from realtime import background_cpu, setup_realtime

    stop = install_signal_handlers()
    if not args.no_log:  # a log that cannot be written is refused first, leaving nothing behind
        try:
            check_log_path(args.out)
        except RecorderError as exc:
            print(f"controller: {exc}", file=sys.stderr)
            return 2
    try:  # then the bus: a run that cannot start leaves no log file behind
        bus = open_bus(spec, fd=view.bus.fd)
    except BusError as exc:
        print(f"controller: {exc}", file=sys.stderr)
        return 2
    recorder = None
    try:
        urdf = Path(view.robot.urdf_path)
        if args.no_log:
            raise _NoLog
        recorder = Recorder(args.out, view.robot.dof, flatten(view) | {"run.nric": str(comp == "nric"),
                                                                      "run.compensation": comp,
                                                                      "run.lockstep": str(lockstep)},
                            {urdf.name: urdf.read_bytes()}, record_own=not args.no_record_own,
                            blocking=lockstep, frames=view.bus.record_frames,
                            background_cpu=background_cpu() if not lockstep and not args.no_rt else None,
                            live_port=args.live, split=split, run_id=args.run_id)
    except _NoLog:
        pass
    except (RecorderError, OSError) as exc:
        bus.shutdown()
        print(f"controller: {exc}", file=sys.stderr)
        return 2
    try:
        res = run(view, bus, recorder, lockstep=lockstep, compensation=comp, duration_s=duration,
                  stop=stop, realtime_setup=None if args.no_rt else setup_realtime, poll_rx=not args.no_rt)
    finally:
        bus.shutdown()
        ok = recorder.close() if recorder is not None else True
    res.dropped_records = recorder.dropped if recorder is not None else 0
    if recorder is not None and recorder.failed and res.exit_code == 0:
        # control finished safely, but the run's log is cut: not a clean result
        res.exit_code, res.reason = 1, (f"the log {args.out} failed after {recorder.failed_at} records "
                                        "(control continued to the end)")
    summary = (f"{res.cycles} cycles, {res.missed} missed deadlines, {res.stale} stale TPDO uses, "
               f"{res.saturated} saturated, {res.rate_limited} rate-limited, {res.dropped_records} log records dropped"
               + ("" if ok else "; the log did not finish cleanly"))
    if res.timing:
        print("controller: timing " + json.dumps(res.timing), flush=True)
    if res.bus_load:
        print(f"controller: {describe_bus_load(res.bus_load)}", flush=True)
    if split is not None and args.out:
        from logformat.split import part_path, run_files
        parts = run_files(args.out)
        args.out = (f"{len(parts)} files {part_path(args.out, 0)} .. {parts[-1].name}" if parts
                    else f"none ({part_path(args.out, 0)} not written)")
    if args.summary:
        Path(args.summary).write_text(json.dumps({k: getattr(res, k) for k in SUMMARY_KEYS}) + "\n")
    if res.exit_code == 0:
        print(f"controller: done ({res.reason}): {summary}; log {args.out or 'none'}", flush=True)
    else:
        print(f"controller: fault: {res.reason}", file=sys.stderr)
        print(f"controller: {summary}; log {args.out or 'none'}", flush=True)
    return res.exit_code


def exit_now(rc: int) -> None:
    """Exit without the interpreter's teardown: by now the bus is shut down, the log's child
    has finished and been waited for, and the output is flushed here. The teardown of the
    loaded modules (numpy, Pinocchio, numba) took ~150 ms, which after a fault is time the
    process holds its caller (a supervisor, a test) for nothing."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    exit_now(main())
