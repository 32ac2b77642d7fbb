"""The ``hil`` command (also ``python -m hil``)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drivers.errors import BusError, BusSpecError, DriverError
from scenario import ConfigError, load_scenario, scenario_names


def cmd_scenarios(args) -> int:
    for name in scenario_names():
        s = load_scenario(name)
        print(f"{name:22s} {s.robot.model:8s} {s.run.rate_hz:6g} Hz  {s.description}")
    return 0


def cmd_bus_demo(args) -> int:
    from hil.busdemo import run
    return run(args.robot, args.bus, args.cycles, args.every)


def cmd_run(args) -> int:
    from hil.run import run
    mode = "lockstep" if args.lockstep else "realtime" if args.realtime else None
    from logformat.split import Split
    return run(args.scenario, bus=args.bus, duration=args.duration, nric=False if args.no_nric else None,
               compensation=args.compensation, overrides=args.set, mode=mode, out=args.out, force=args.force,
               live=args.live,
               record_frames=args.record_frames, split=Split.from_cli(args.split_size, args.split_duration))


def cmd_export(args) -> int:
    from hil.export import export
    out, n, complete = export(args.log, args.format, args.out)
    note = "" if complete else " (the log was cut short: exported as far as it goes)"
    print(f"export: wrote {n} frames to {out}{note}")
    return 0


def cmd_replay(args) -> int:
    from hil.replay import as_json, replay
    mode = "lockstep" if args.lockstep else "realtime" if args.realtime else None
    r = replay(args.record, getattr(args, "as"), scenario=args.scenario, overrides=args.set, mode=mode,
               say=lambda *a: print(*a, file=sys.stderr, flush=True))
    print(as_json(r) if args.json else r.text)
    return r.exit_code


def cmd_inspect(args) -> int:
    from hil.inspect import inspect_logs
    from logformat.reader import check_mcap, read_logs
    for p in args.logs:
        check_mcap(p, "inspect")
    if not args.smooth >= 0:
        raise ValueError(f"inspect: --smooth must be a width in seconds >= 0 (0: no smoothing), got {args.smooth}")
    logs = read_logs(args.logs)  # read once: the text and the figure
    text, rc = inspect_logs(logs, args.json, args.smooth)
    print(text)
    if args.plot:
        from hil.plot import plot_logs
        out, _ = plot_logs(logs, args.plot)  # a split run's parts: one curve
        print(f"hil: plot written to {out}", file=sys.stderr)
    return rc


def cmd_jitter(args) -> int:
    from hil.jitter import jitter
    return jitter(args.scenario, rate=args.rate, duration=args.duration, bus=args.bus, plot=args.plot,
                  as_json=args.json, out=args.out, rt=not args.no_rt, force=args.force)


def cmd_sweep(args) -> int:
    from hil.sweep import sweep
    return sweep(args.sweep, engine=args.engine, jobs=args.jobs, address=args.address, out=args.out,
                 logs=not args.no_logs)


def cmd_robustness(args) -> int:
    from hil.robustness import robustness
    return robustness(args.out, engine=args.engine, jobs=args.jobs, address=args.address,
                      report_only=args.report_only, studies=tuple(args.study) if args.study else None)


def cmd_tune(args) -> int:
    from hil.tuning import tune
    return tune(tuple(args.arms), jobs=args.jobs, out=args.out, report_only=args.report_only)


def cmd_friction_fit(args) -> int:
    from hil.friction_fit import friction_fit_cli
    return friction_fit_cli(args.log, out=args.out, v_min=args.v_min, as_json=args.json)


def cmd_reproduce(args) -> int:
    from hil.reproduce import RowsError, reproduce
    try:
        return reproduce(args.out_dir, bus=args.bus, duration=args.duration, seeds=tuple(args.seeds),
                         baselines=not args.no_baselines, report_only=args.report_only)
    except RowsError as exc:  # the rows unreadable: said, nothing written
        print(f"hil reproduce: {exc}", file=sys.stderr)
        return 2


def build_parser() -> argparse.ArgumentParser:
    from hil.analysis import SMOOTH_S
    from hil.run import COMPENSATIONS
    ap = argparse.ArgumentParser(prog="hil", description="lwa3-hil: hardware-in-the-loop CAN stack for an LWA3-style arm "
                                 "(results on stdout, diagnostics and progress on stderr)")
    ap.add_argument("--version", action="version", version=f"%(prog)s {version()}",
                    help="print the version and exit")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("scenarios", help="list the shipped scenarios, one line each")
    p.set_defaults(func=cmd_scenarios)
    p = sub.add_parser("run", help="run a scenario: sim target + controller, one merged MCAP, a summary")
    p.add_argument("scenario", help="scenario name (hil scenarios) or YAML path")
    p.add_argument("--bus", default="auto", help="INTERFACE:CHANNEL or auto (vcan0, else in-process virtual)")
    p.add_argument("--duration", type=float, help="run length [s] (default: the scenario's; inf: until SIGTERM/SIGINT)")
    p.add_argument("--no-nric", action="store_true", help="impedance control alone (= --compensation none)")
    p.add_argument("--compensation", choices=COMPENSATIONS,
                   help="what acts beside the impedance law: nric (eq. 24), none, dob, friction_ff "
                        "(default: the scenario's controller.nric.enabled)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one scenario key by its dotted path, e.g. controller.nric.gamma=0.2 or "
                        "plant.friction.0.coulomb=0.02 (repeatable; validated like the file)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true",
                      help="the sim integrates exactly one period per SYNC, as fast as the machine goes (deterministic)")
    mode.add_argument("--realtime", action="store_true", help="the loop runs on the wall clock at the scenario's rate")
    p.add_argument("--out", help="MCAP to write (default logs/<timestamp>-<scenario>[-nonric].mcap)")
    p.add_argument("--force", action="store_true", help="run even if the bus budget exceeds 100%%")
    p.add_argument("--live", nargs="?", type=int, const=8765, metavar="PORT",
                   help="watch the run in Foxglove: its channels over the Foxglove WebSocket protocol on "
                        "127.0.0.1:PORT (default 8765), decimated to 50 Hz")
    p.add_argument("--record-frames", action="store_true",
                   help="log every raw CAN frame to /can/frames (for hil export; off by default)")
    p.add_argument("--split-size", type=float, metavar="MB",
                   help="rotate the logs (no merge): a new complete MCAP file after MB megabytes, OUT_00000.mcap, ...")
    p.add_argument("--split-duration", type=float, metavar="S",
                   help="rotate the logs (no merge): a new complete MCAP file every S seconds of log time")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("export", help="a log's raw CAN frames (/can/frames) as candump, ASC, BLF or TRC")
    p.add_argument("log", help="MCAP written with --record-frames")
    p.add_argument("--format", required=True, choices=("candump", "asc", "blf", "trc"),
                   help="candump -L log, Vector ASC or BLF, PEAK TRC (python-can's writers)")
    p.add_argument("--out", help="file to write (default: the log's path with .log/.asc/.blf/.trc)")
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("replay", help="play one side of a recorded bus against the other side live and compare, "
                                      "cycle by cycle (exit 1 when they differ: a regression check)")
    p.add_argument("record", help="MCAP written with --record-frames, or a python-can log (.asc .blf .trc .log .csv "
                                  ".mf4) with --scenario")
    p.add_argument("--as", required=True, choices=("arm", "master"),
                   help="arm: the record's arm frames answer a live master and controller, whose frames are compared; "
                        "master: the record's master frames drive a live sim arm, whose answers are compared")
    p.add_argument("--scenario", help="the scenario the record ran (required for a foreign log; an MCAP's own by default)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="change the live side's scenario by a dotted key, e.g. controller.impedance.stiffness=[60,1000] "
                        "(repeatable; as hil run --set)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true",
                      help="frames strictly in order, one sim period per SYNC: compared bit for bit (default for a "
                           "lock-step record)")
    mode.add_argument("--realtime", action="store_true",
                      help="frames at their recorded times, the live side on the wall clock: compared by what each "
                           "cycle carries, timing-tolerant (default for a real-time record)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_replay)
    p = sub.add_parser("inspect", help="summarize run logs: topics, timing, bus load, identified impedance")
    p.add_argument("logs", nargs="+", help="MCAP files")
    p.add_argument("--json", action="store_true", help="print a JSON list with one object per file (also for one file)")
    p.add_argument("--smooth", type=float, default=SMOOTH_S, metavar="S",
                   help=f"width [s] of the zero-phase smoothing of f, e, v before least squares (default {SMOOTH_S}; "
                        "keep it well below the period of the fastest excitation)")
    p.add_argument("--plot", metavar="OUT.png", help="force against displacement per axis, ideal vs actual, and time plots (logs overlaid)")
    p.set_defaults(func=cmd_inspect)
    p = sub.add_parser("reproduce", help="run every paper scenario with and without NRIC, write docs/RESULTS.md")
    p.add_argument("--out-dir", help="where RESULTS.md and results/*.png go (default docs/)")
    p.add_argument("--bus", default="auto", help="INTERFACE:CHANNEL or auto (vcan0, else in-process virtual)")
    p.add_argument("--duration", type=float, help="override every scenario's duration [s]")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="N",
                   help="the sim's noise seeds (run.seed); the first makes the table and figures, all the spread "
                        "over seeds (default 0)")
    p.add_argument("--no-baselines", action="store_true",
                   help="skip the dob and friction_ff baselines on the friction scenarios")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write RESULTS.md from the committed rows (docs/results/rows.json)")
    p.set_defaults(func=cmd_reproduce)
    p = sub.add_parser("sweep", help="a parameter study: every point one lock-step run, rows in DIR/results.csv/.json")
    p.add_argument("sweep", metavar="SWEEP.yaml", help="sweep file (scenario, duration_s, grid, random, seeds, compensation; "
                                                         "see hil/sweep.py), or the name of a shipped one")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: a process per point on this machine (default); ray: a Ray task per point")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="points at once (local: default the CPU count; ray: CPUs of the local cluster it starts, "
                        "or the cap on points in flight with --address)")
    p.add_argument("--address", metavar="ADDR", help="join the Ray cluster whose head is at ADDR (host:port, as "
                                                     "'ray start --head' prints); without it --engine ray starts a local one")
    p.add_argument("--out", metavar="DIR", help="results, figures and runs/ (default logs/sweep-<name>); "
                                                "a rerun into DIR skips the points already done")
    p.add_argument("--no-logs", action="store_true", help="delete each point's MCAP once its row is written")
    p.set_defaults(func=cmd_sweep)
    from hil.tuning import ARMS
    p = sub.add_parser("tune", help="the one tuning procedure of NRIC's K_P and the DOB's bandwidth (the tune-*.yaml "
                                    "sweeps), its table in docs/TUNING.md")
    p.add_argument("arms", nargs="*", default=list(ARMS), metavar="ARM",
                   help=f"the arms to run the sweeps of ({', '.join(ARMS)}; default both)")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="as hil sweep --jobs (default 1)")
    p.add_argument("--out", metavar="DIR", help="the sweeps' directories go here (default logs/tune; resumable)")
    p.add_argument("--report-only", action="store_true", help="no runs: the table from the sweeps' results")
    p.set_defaults(func=cmd_tune)
    p = sub.add_parser("friction-fit", help="identify joint friction (Coulomb, breakaway, Stribeck, viscous) from "
                                            "a run's log, with its error")
    p.add_argument("log", metavar="LOG.mcap", help="a run's log (best: hil reproduce's friction identification run)")
    p.add_argument("--out", metavar="FIT.yaml", help="write the fit as a controller.friction_ff section")
    p.add_argument("--v-min", type=float, default=2e-3, metavar="RAD_S",
                   help="slowest joint speed a sample may have (default 0.002 rad/s)")
    p.add_argument("--json", action="store_true", help="print the fits as JSON")
    p.set_defaults(func=cmd_friction_fit)
    p = sub.add_parser("robustness", help="the robustness study: the robustness-*.yaml sweeps, then docs/ROBUSTNESS.md")
    p.add_argument("--out", metavar="DIR", help="the sweeps' directories go here (default logs/sweeps; resumable)")
    p.add_argument("--engine", choices=("local", "ray"), default="local", help="as hil sweep --engine")
    p.add_argument("--jobs", type=int, metavar="N", help="as hil sweep --jobs")
    p.add_argument("--address", metavar="ADDR", help="as hil sweep --address (a Ray cluster's head)")
    p.add_argument("--study", action="append", metavar="NAME",
                   help="run only this study (robustness-NAME.yaml; repeatable); the document is written from "
                        "every study's committed rows")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write docs/ROBUSTNESS.md from the committed rows in docs/robustness/")
    p.set_defaults(func=cmd_robustness)
    p = sub.add_parser("jitter", help="the real loop's timing against the machine's floor (cyclictest, empty loop)")
    p.add_argument("--scenario", help="scenario name or YAML path (default planar-friction)")
    p.add_argument("--rate", type=float, help="loop rate [Hz] (default: the scenario's)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds per phase (5 phases; default 10)")
    p.add_argument("--bus", default="auto", help="socketcan:IFACE, or udp_multicast:GROUP inside 'unshare -n'")
    p.add_argument("--plot", metavar="OUT.png", help="histogram of wake lateness, ours against the floors")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", help="MCAP to keep (default logs/<timestamp>-jitter-<scenario>.mcap)")
    p.add_argument("--no-rt", action="store_true", help="no SCHED_FIFO/affinity/mlockall anywhere")
    p.add_argument("--force", action="store_true", help="run even if the bus budget exceeds 100%%")
    p.set_defaults(func=cmd_jitter)
    p = sub.add_parser("bus-demo", help="bring up the simulated arm over the bus and show a live joint table")
    p.add_argument("--robot", choices=("planar3", "lwa3"), default="lwa3", help="which arm to bring up (default lwa3)")
    p.add_argument("--bus", default="auto", help="INTERFACE:CHANNEL or auto (default)")
    p.add_argument("--cycles", type=int, default=1000, help="cycles to run (default 1000)")
    p.add_argument("--every", type=int, default=250, help="print the table every N cycles")
    p.set_defaults(func=cmd_bus_demo)
    return ap


def version() -> str:
    """The installed package's version (pyproject.toml), or the source tree's when not installed."""
    from importlib.metadata import PackageNotFoundError, version as _version
    try:
        return _version("lwa3-hil")
    except PackageNotFoundError:
        import tomllib
        return tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())["project"]["version"]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, BusSpecError, ValueError) as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 2
    except (DriverError, BusError) as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
