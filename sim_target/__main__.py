"""python -m sim_target --robot {planar3,lwa3} --bus SPEC [--scenario S] [--lockstep|--realtime] [--seed N] [--out TRUTH.mcap] [--trace T.npz] [--extra-node FILE[:NODE_ID][:dictionary|:joint=K]] [--unconfigured-ft SERIAL]

Runs every node of the arm (joints + F/T sensor) in one process until SIGTERM/SIGINT,
and beside them a node for each --extra-node device file (EDS or DCF); a CiA 402
drive's file with :joint=K replaces the arm's joint node K on the plant.
Exit codes: 0 done, 2 bad input, 1 runtime fault.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys

from drivers.bus import open_bus, resolve_bus_spec
from drivers.errors import BusError, BusSpecError
from scenario import ConfigError, load_scenario

DEFAULT_SCENARIO = {"planar3": "planar-ideal", "lwa3": "lwa3-sinusoid"}


def serial_number(text: str) -> int:
    """``--unconfigured-ft``: a serial number, decimal or 0x hexadecimal, 1..0xFFFFFFFF (0 is
    the arm's own F/T sensor's)."""
    try:
        value = int(text, 0)
    except ValueError:
        value = -1
    if not 1 <= value <= 0xFFFF_FFFF:
        raise argparse.ArgumentTypeError(f"serial number {text!r}: 1..0xFFFFFFFF (decimal or 0x hexadecimal) "
                                         "expected (0 is the arm's own F/T sensor's)")
    return value


def main(argv: list[str] | None = None) -> int:
    # one line at a time to whoever reads our stdout (an orchestrator waits for "operation
    # enabled"): a pipe is otherwise block-buffered unless PYTHONUNBUFFERED is set
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)
    ap = argparse.ArgumentParser(prog="python -m sim_target", description=__doc__.split("\n\n")[1])
    ap.add_argument("--robot", choices=("planar3", "lwa3"), required=True)
    ap.add_argument("--bus", required=True, help="INTERFACE:CHANNEL (socketcan:vcan0, udp_multicast:GROUP) or auto")
    ap.add_argument("--scenario", help="scenario name or YAML path (default: the robot's paper scenario)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true")
    mode.add_argument("--realtime", action="store_true")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--out", help="write /sim/truth (true f_ext, friction, q, dq per cycle) to this MCAP file")
    ap.add_argument("--split-size", type=float, metavar="MB", help="rotate --out: a new MCAP file after MB megabytes")
    ap.add_argument("--split-duration", type=float, metavar="S", help="rotate --out: a new MCAP file every S s")
    ap.add_argument("--run-id", metavar="ID",
                    help="the run id every split part of the truth file carries (hil run passes the daemon's)")
    ap.add_argument("--wire-time", action="store_true",
                    help="emulate wire time at the scenario's bit rate (also bus.wire_time in the scenario)")
    ap.add_argument("--no-rt", action="store_true",
                    help="real-time mode without SCHED_FIFO/affinity/mlockall (they are used when permitted)")
    ap.add_argument("--trace", metavar="FILE.npz",
                    help="real time: write when each SYNC arrived and was answered (the last 262,144) and the "
                         "loop's pauses over 10 ms to this file at exit (sim_target.runner.SyncTrace)")
    ap.add_argument("--cycles", type=int, default=0, help="exit after this many SYNCs (0 = until signalled)")
    ap.add_argument("--extra-node", action="append", default=[], metavar="FILE[:NODE_ID][:dictionary|:joint=K]",
                    help="also serve the device an EDS or DCF describes, on NODE_ID (default: the DCF's "
                         "[DeviceComissioning] NodeID), as a plain dictionary node; a CiA 402 drive's file as the "
                         "drive of plant joint K in place of the arm's joint node K with ':joint=K', as its "
                         "dictionary only "
                         "with ':dictionary' (repeatable; docs/PROTOCOL.md 'Devices from an EDS')")
    ap.add_argument("--unconfigured-ft", type=serial_number, metavar="SERIAL",
                    help="also a spare F/T sensor without a node id (0xFF) and with serial number SERIAL "
                         "(0x1018:4, 1..0xFFFFFFFF): it waits for an LSS master (CiA 305) to give it one")
    args = ap.parse_args(argv)
    from logformat.split import Split
    try:
        split = Split.from_cli(args.split_size, args.split_duration)
    except ValueError as exc:
        ap.error(str(exc))  # exit 2, one line
    if split is not None and not args.out:
        ap.error("--split-size/--split-duration rotate the --out file: give --out")
    from sim_target.extra_nodes import JointDriveFile, check_joints, check_node_ids, load_extra_node, parse_extra_node
    try:
        scenario = load_scenario(args.scenario or DEFAULT_SCENARIO[args.robot])
        if scenario.robot.model != args.robot:
            raise ConfigError(f"scenario is for robot {scenario.robot.model!r}, but --robot is {args.robot!r}",
                              scenario.source, None, "robot.model")
        if args.seed is not None:
            scenario = dataclasses.replace(scenario, run=dataclasses.replace(scenario.run, seed=args.seed))
        spec, _ = resolve_bus_spec(args.bus, standalone=True)
        extra = [load_extra_node(parse_extra_node(s), fd=scenario.bus.fd) for s in args.extra_node]
        r = scenario.robot
        replaced = check_joints(extra, r.dof, hub=scenario.bus.hub_node_id is not None)
        check_node_ids(extra, {**{nid: f"the arm's joint {i}" for i, nid in enumerate(r.joint_ids, 1)
                                  if i not in replaced},
                               r.ft_node_id: "the arm's F/T sensor",
                               **({scenario.bus.hub_node_id: "the arm's CAN FD hub"}
                                  if scenario.bus.hub_node_id is not None else {})})
    except (ConfigError, BusSpecError, ValueError) as exc:
        print(f"sim_target: {exc}", file=sys.stderr)
        return 2
    lockstep = not args.realtime if (args.lockstep or args.realtime) else scenario.run.mode == "lockstep"
    if scenario.bus.loss.any:
        print("sim_target: bus.loss is drawn on the in-process lock-step bus of 'hil run' only: expected no "
              "bus.loss for a sim target process", file=sys.stderr)
        return 2
    if not lockstep and not args.no_rt:
        from realtime import check_env
        try:
            check_env()  # the sim keeps off the loop's CPU: a bad $HIL_LOOP_CPU is an input error
        except ValueError as exc:
            print(f"sim_target: {exc}", file=sys.stderr)
            return 2
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner
    trace_file = None
    if args.trace and lockstep:
        print("sim_target: --trace records real-time runs only; ignored in lock-step", file=sys.stderr)
    elif args.trace:
        try:  # opened now: a path that cannot be written is said before the run, not after it
            trace_file = open(args.trace, "wb")
        except OSError as exc:
            print(f"sim_target: cannot write --trace {args.trace}: {exc.strerror}", file=sys.stderr)
            return 2

    def drop_trace() -> None:  # a refusal after it was opened: nothing ran, no empty trace left behind
        if trace_file is not None:
            trace_file.close()
            os.unlink(args.trace)
    try:
        bus = open_bus(spec, fd=scenario.bus.fd)
    except BusError as exc:
        drop_trace()
        print(f"sim_target: {exc}", file=sys.stderr)
        return 2
    arm = SimArm(scenario, lockstep=lockstep, extra_devices=extra)
    spare = arm.add_unconfigured_ft(args.unconfigured_ft) if args.unconfigured_ft is not None else None
    if args.out:
        from scenario import flatten
        from logformat.truth import TruthWriter
        try:
            # the child now, before the real-time set-up and the first SYNC
            # real time: the loop never waits for the writer (a full pipe drops, counted)
            arm.truth = TruthWriter(args.out, flatten(scenario), split=split, run_id=args.run_id,
                                    n_joints=scenario.robot.dof, blocking=lockstep)
        except OSError as exc:
            bus.shutdown()
            drop_trace()
            print(f"sim_target: cannot write --out {args.out}: {exc.strerror}", file=sys.stderr)
            return 2
    # its own process in real time: it may poll for the SYNC (SimRunner.SYNC_SPIN_NS)
    runner = SimRunner(bus, arm, wire_time=True if args.wire_time else None,
                       sync_spin_ns=SimRunner.SYNC_SPIN_NS if not lockstep and not args.no_rt else None)
    if trace_file is not None:
        from sim_target.runner import SyncTrace
        runner.trace = SyncTrace()
    signal.signal(signal.SIGTERM, lambda *_: runner.stop_event.set())
    signal.signal(signal.SIGINT, lambda *_: runner.stop_event.set())
    joints = ", ".join([str(j.node_id) for j in arm.joints] + [f"{d.node_id} (joint {d.joint}, {d.path.name})"
                                                              for d in extra if isinstance(d, JointDriveFile)])
    print(f"sim_target: {args.robot} with nodes {joints} "
          f"and F/T {scenario.robot.ft_node_id}"
          + (f" and the CAN FD arm hub {arm.hub.node_id}" if arm.hub is not None else "")
          + "".join(f" and {dev.name} ({dev.path.name}) {dev.node_id}" for dev in extra)
          + (f" and a spare F/T sensor (serial {spare.serial_number}) waiting for LSS" if spare is not None else "")
          + f" on {spec} ({'lock-step' if lockstep else 'real-time'})",
          flush=True)
    if not lockstep and not args.no_rt:
        from realtime import background_cpu, setup_realtime
        # below the daemon's priority 80 and off the loop's CPU (realtime.loop_cpu)
        bg = background_cpu()
        # the collector off in the loop, as in the daemon: the sim makes no cyclic garbage
        # (counted at the exit below), and a collection of its heap stalled a SYNC answer
        # for tens of ms (all TPDOs missing for 22 ms at 500 Hz while the stall probes saw
        # the machine run)
        for line in setup_realtime(70, bg if bg is not None else sorted(os.sched_getaffinity(0))[0]):
            print(f"sim_target: {line}", flush=True)
    try:
        runner.run(until=(lambda: arm.cycles >= args.cycles) if args.cycles else None)
    except BusError as exc:
        print(f"sim_target: bus failure: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
        print(f"sim_target: {arm.cycles} SYNCs received", flush=True)
        import gc
        import json
        print("sim_target: timing " + json.dumps(runner.times.summary()), flush=True)
        print("sim_target: frames " + json.dumps({"in": runner.frames_in, "out": runner.frames_out,
                                                  "send_errors": runner.send_errors,
                                                  "first_send_error": runner.first_send_error}), flush=True)
        if trace_file is not None:
            try:
                with trace_file:
                    runner.trace.save(trace_file)
                print(f"sim_target: wrote the SYNC trace to {args.trace}", flush=True)
            except OSError as exc:
                print(f"sim_target: writing --trace {args.trace} failed: {exc.strerror}", file=sys.stderr, flush=True)
        if not gc.isenabled():  # what the collector would have found: cyclic garbage of the loop
            print(f"sim_target: garbage collector: {gc.collect()} unreachable objects at the end "
                  "(off in the loop)", flush=True)
        if arm.truth is not None:
            dropped = arm.truth.dropped
            if arm.truth.close():
                print(f"sim_target: wrote {arm.truth.count - dropped} /sim/truth messages to {args.out}"
                      + (f"; {dropped} dropped: the writer fell behind and the loop did not wait for it "
                         "(the file's truth_writer metadata)" if dropped else ""), flush=True)
            else:
                print(f"sim_target: the truth log {args.out} did not finish cleanly (its writer failed or "
                      "timed out; it is cut at its last complete chunk)", file=sys.stderr, flush=True)
    return 0 if arm.truth is None or not arm.truth.failed else 1


if __name__ == "__main__":
    sys.exit(main())
