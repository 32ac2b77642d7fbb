"""The ``hil`` command (also ``python -m hil``)."""
from __future__ import annotations

import argparse
import sys

from drivers.errors import BusError, BusSpecError, DriverError
from hil.config import ConfigError, load_scenario, scenario_names


def cmd_scenarios(args) -> int:
    for name in scenario_names():
        s = load_scenario(name)
        print(f"{name:22s} {s.robot.model:8s} {s.run.rate_hz:6g} Hz  {s.description}")
    return 0


def cmd_bus_demo(args) -> int:
    from hil.busdemo import run
    return run(args.robot, args.bus, args.cycles, args.every)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil", description="lwa3-hil: hardware-in-the-loop CAN stack for an LWA3-style arm")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("scenarios", help="list the shipped scenarios, one line each")
    p.set_defaults(func=cmd_scenarios)
    p = sub.add_parser("bus-demo", help="bring up the simulated arm over the bus and show a live joint table")
    p.add_argument("--robot", choices=("planar3", "lwa3"), default="lwa3")
    p.add_argument("--bus", default="auto", help="INTERFACE:CHANNEL or auto (default)")
    p.add_argument("--cycles", type=int, default=1000, help="cycles to run (default 1000)")
    p.add_argument("--every", type=int, default=250, help="print the table every N cycles")
    p.set_defaults(func=cmd_bus_demo)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, BusSpecError) as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 2
    except (DriverError, BusError) as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
