"""Issue 8 benchmark targets: hil jitter for planar-friction at 1000 Hz and lwa3-sinusoid at
333 Hz and 500 Hz, packed RPDOs on, each phase --seconds long (60 by default).

    unshare -n .venv/bin/python benchmarks/bench_jitter.py [--seconds 60]

Must run inside a private network namespace (udp_multicast); prints each hil jitter
report and a summary line per target against the targets: our p99 <= 1.5x the floor's
p99 under the same load, misses <= floor + 5 per 10,000 cycles, worst-case bus load <= 80%.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
TARGETS = (("planar-friction", 1000.0), ("lwa3-sinusoid", 333.0), ("lwa3-sinusoid", 500.0))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    a = ap.parse_args()
    from scenario import scenario_path
    from realtime.netns import in_private_netns
    from hil.jitter import format_text
    if not in_private_netns():
        sys.exit("bench_jitter: run me inside a private network namespace: unshare -n ... (never multicast here)")
    tmp = Path(tempfile.mkdtemp(prefix="bench-jitter-"))
    for scen, rate in TARGETS:
        d = yaml.safe_load(scenario_path(scen).read_text())
        d.setdefault("bus", {})["packed_rpdo"] = True
        f = tmp / f"{scen}-packed.yaml"
        f.write_text(yaml.safe_dump(d))
        r = subprocess.run([sys.executable, "-m", "hil", "jitter", "--scenario", str(f), "--rate", str(rate),
                            "--duration", str(a.seconds), "--bus", "udp_multicast:239.74.163.11", "--json",
                            "--out", str(tmp / f"{scen}-{rate:g}.mcap"), "--plot", str(tmp / f"{scen}-{rate:g}.png")],
                           cwd=ROOT, capture_output=True, text=True)
        if not r.stdout.strip():
            print(f"{scen} {rate:g} Hz: hil jitter failed: {r.stderr.strip()[-300:]}", flush=True)
            continue
        res = json.loads(r.stdout.strip().splitlines()[-1])
        print(format_text(res), flush=True)
        ratio = res.get("p99_ratio_vs_floor", {})
        extra = res.get("extra_misses_per_10k", {})
        load = res.get("bus_load_measured", {}).get("load_worst")
        print(f"SUMMARY {scen} {rate:g} Hz: p99 ratios {ratio}, extra misses/10k {extra}, "
              f"measured worst-case load {load}, controller exit {res['controller'].get('exit_code')}"
              f"{' (' + res['controller']['fault'] + ')' if res['controller'].get('fault') else ''}\n", flush=True)


if __name__ == "__main__":
    main()
