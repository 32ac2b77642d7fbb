"""``hil sweep SWEEP.yaml``: a parameter study, every point one lock-step run (DESIGN 3.8).

The sweep file::

    scenario: planar-friction         # a shipped name or a path (relative to this file)
    duration_s: 5                     # optional: run.duration_s of every point
    tuned: planar-friction            # optional: every point at the gains hil tune chose for this
                                      # arm (scenario/tuned.yaml: NRIC's K_P, the DOB's bandwidth),
                                      # each a one-value grid key (so in the rows); a key the grid
                                      # sweeps keeps the grid's values
    grid:                             # dotted key -> values; the product is taken
      controller.nric.gamma: [0.2, 0.3]
      plant.mass_scale: [1.0, 1.2]
    random:                           # optional: dotted key -> [low, high], uniform
      samples: 4                      # draws, each combined with every grid point
      seed: 1
      plant.friction.0.coulomb: [0.01, 0.03]
    seeds: [0, 1, 2]                  # optional: run.seed of the sim (default: the scenario's)
    compensation: [nric, none]        # optional (default [nric])

The points are the product grid x random samples x seeds x compensation, in that order.
Every point runs through :func:`hil.run.run_outcome` (the code of ``hil run``) on its own
in-process virtual bus in lock-step, its scenario validated exactly like ``--set`` (a bad
key or value refuses the whole sweep, exit 2, before anything runs). Its row: the point's
values, the identified k, d, m per task axis with their errors against the desired, the
RMS against the ideal impedance, the stiffer-than-ideal ratio, the Z(jw) verdict and its
lowest coherence (hil.frequency), per wall axis the contact figures (CONTACT_FIELDS,
hil.analysis.contact_figures), stuck axes, status, exit
code and reason, wall time. A point is identified by a hash of its resolved scenario and
compensation, so a rerun into the same ``--out`` skips the points already done (status
``ok`` or ``fault``: a finished run; ``lost``, ``error`` and ``interrupted`` run again).

Engines: ``local`` runs each point in its own process forked from this one, at most
``--jobs`` at a time (a dead process is that point's ``lost`` row, nothing else); ``ray``
submits each point as a Ray task (one CPU) to a cluster at ``--address`` or a local one it
starts (joining a cluster, the job carries this checkout's code; on a local one the workers
import it in place). Only this process writes results: the
workers return rows (and, on Ray, the log files' bytes).
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import itertools
import json
import math
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import yaml

from scenario import SCENARIO_DIR, ConfigError, Override, flatten, load_scenario, load_yaml, scenario_names, split_key

SWEEP_DIR = SCENARIO_DIR / "sweeps"
"""The shipped sweep files (``hil sweep NAME`` finds them by name)."""
DONE = ("ok", "fault")
"""Statuses of a finished run: a rerun skips these points."""
RAY_INSTALL = "pip install 'ray>=2.9' into the project's environment (it is in the test extra: pip install -e '.[test]')"
PACKAGES = ("drivers", "controller", "sim_target", "hil", "realtime", "logformat", "scenario")
"""The project's packages, shipped to Ray workers with the job."""


# --------------------------------------------------------------------------- the sweep file

@dataclasses.dataclass(frozen=True)
class Point:
    """One run of the sweep."""

    index: int
    id: str
    """hash of the resolved scenario and the compensation (what resume matches on)"""
    scenario: str
    overrides: tuple[Override, ...]
    values: dict[str, Any]
    """the swept keys' values (grid, random), in column order"""
    seed: int
    compensation: str
    axes: tuple[str, ...]
    duration_s: float

    def task(self) -> dict:
        """What a worker needs (plain data: it crosses a process or a network)."""
        return {"index": self.index, "id": self.id, "scenario": self.scenario, "compensation": self.compensation,
                "overrides": [[o.key, o.value, o.origin] for o in self.overrides]}


@dataclasses.dataclass(frozen=True)
class Sweep:
    file: Path
    scenario: str
    keys: tuple[str, ...]
    """the swept keys, grid first then random, as in the file"""
    points: tuple[Point, ...]
    axes: tuple[str, ...]
    contact_axes: tuple[str, ...] = ()
    """the axes with a ``wall`` in any point's scenario: rows get CONTACT_FIELDS for them"""


def sweep_path(name_or_path: str) -> Path:
    """A shipped sweep name -> its file; anything else is a path."""
    shipped = SWEEP_DIR / f"{name_or_path}.yaml"
    if not Path(name_or_path).suffix and shipped.is_file():
        return shipped
    return Path(name_or_path)


def shipped_sweeps() -> list[str]:
    return sorted(p.stem for p in SWEEP_DIR.glob("*.yaml"))


def load_sweep(name_or_path: str | Path) -> Sweep:
    """Parse and validate a sweep file and every point's scenario (ConfigError naming the
    file, line, key and what was expected)."""
    path = sweep_path(str(name_or_path))
    hint = f" (shipped sweeps: {', '.join(shipped_sweeps())})" if shipped_sweeps() else ""
    doc = load_yaml(path, empty="expected scenario, grid, seeds, compensation, ...",
                    not_found=f"sweep file not found{hint}")
    file, root, err, value = doc.file, doc.root, doc.err, doc.value

    top = {name: (k, v) for name, k, v in doc.mapping(root, "")}
    known = ("scenario", "duration_s", "tuned", "grid", "random", "seeds", "compensation")
    for name, (k, _) in top.items():
        if name not in known:
            raise err(k, name, f"unknown key; expected one of {', '.join(known)}")
    if "scenario" not in top:
        raise err(root, "scenario", "missing required key (a scenario name or a path to its YAML file)")
    scen_node = top["scenario"][1]
    scen = value(scen_node, "scenario")
    if not isinstance(scen, str) or not scen:
        raise err(scen_node, "scenario", f"expected a scenario name or path, got {scen!r}")
    if scen not in scenario_names():
        p = Path(scen)
        if p.suffix or (path.parent / p).exists():  # a path, relative to the sweep file
            scen = str(p if p.is_absolute() else (path.parent / p).resolve())
    try:
        base = load_scenario(scen)
    except ConfigError as exc:
        raise err(scen_node, "scenario", exc.detail if exc.file is None else str(exc)) from None

    fixed: list[Override] = []
    duration = base.run.duration_s
    if "duration_s" in top:
        node = top["duration_s"][1]
        d = value(node, "duration_s")
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not d > 0:
            raise err(node, "duration_s", f"expected a run length in seconds > 0, got {d!r}")
        duration = float(d)
        fixed.append(Override("run.duration_s", duration, f"{doc.where(node)}: duration_s={d}"))

    def check_key(knode, section, key):
        try:
            split_key(key)
        except ValueError as exc:
            raise err(knode, f"{section}.{key}", str(exc)) from None
        if key in ("run.seed", "run.duration_s"):
            raise err(knode, f"{section}.{key}", f"{key} is set by the sweep's "
                      f"{'seeds' if key == 'run.seed' else 'duration_s'} key; expected it there")

    grid: list[tuple[str, list[Override]]] = []
    if "grid" in top:
        for key, knode, vnode in doc.mapping(top["grid"][1], "grid"):
            check_key(knode, "grid", key)
            if not isinstance(vnode, yaml.SequenceNode) or not vnode.value:
                raise err(vnode, f"grid.{key}", "expected a non-empty list of values")
            given = [(n, value(n, f"grid.{key}")) for n in vnode.value]
            grid.append((key, [Override(key, v, f"{doc.where(n)}: grid {key}={_text(v)}") for n, v in given]))
    if "tuned" in top:  # the gains hil tune chose (scenario/tuned.yaml), each a one-value grid key
        from hil.tuning import TUNED_FILE, tuned_overrides
        tnode = top["tuned"][1]
        arm = value(tnode, "tuned")
        try:
            chosen = [s.split("=", 1) for s in tuned_overrides(arm)] if isinstance(arm, str) else None
        except (FileNotFoundError, ValueError) as exc:
            raise err(tnode, "tuned", str(exc)) from None
        if chosen is None:
            raise err(tnode, "tuned", f"expected an arm of {TUNED_FILE.name} (whose tuned gains every point runs "
                      f"at), got {arm!r}")
        swept = {g for g, _ in grid}
        for key, text in chosen:  # a key the grid sweeps keeps the grid's values
            if key not in swept:
                v = json.loads(text)
                grid.append((key, [Override(key, v, f"{doc.where(tnode)}: tuned {arm}: {key}={text}")]))
    draws: list[list[Override]] = [[]]
    random_keys: list[str] = []
    if "random" in top:
        import numpy as np
        rnode = top["random"][1]
        entries = list(doc.mapping(rnode, "random"))
        opts = {name: (k, v) for name, k, v in entries if name in ("samples", "seed")}
        if "samples" not in opts:
            raise err(rnode, "random.samples", "missing required key (how many draws)")
        samples = value(opts["samples"][1], "random.samples")
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise err(opts["samples"][1], "random.samples", f"expected an integer >= 1, got {samples!r}")
        rseed = value(opts["seed"][1], "random.seed") if "seed" in opts else 0
        if isinstance(rseed, bool) or not isinstance(rseed, int) or rseed < 0:
            raise err(opts["seed"][1], "random.seed", f"expected an integer >= 0, got {rseed!r}")
        ranges = []
        for key, knode, vnode in entries:
            if key in ("samples", "seed"):
                continue
            check_key(knode, "random", key)
            if any(key == g for g, _ in grid):
                raise err(knode, f"random.{key}", "also in grid: expected each key in one of grid or random")
            lohi = value(vnode, f"random.{key}")
            if (not isinstance(lohi, list) or len(lohi) != 2
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in lohi) or lohi[0] > lohi[1]):
                raise err(vnode, f"random.{key}", f"expected [low, high] numbers with low <= high, got {lohi!r}")
            ranges.append((key, lohi, doc.where(vnode)))
            random_keys.append(key)
        if not ranges:
            raise err(rnode, "random", "expected at least one dotted key -> [low, high] beside samples and seed")
        rng = np.random.default_rng(rseed)
        draws = []
        for i in range(samples):
            row = []
            for key, (lo, hi), at in ranges:
                if isinstance(lo, int) and isinstance(hi, int):
                    v = int(rng.integers(lo, hi, endpoint=True))
                else:
                    v = float(f"{rng.uniform(lo, hi):.6g}")  # 6 significant digits: readable, exact in the rows
                row.append(Override(key, v, f"{at}: random {key} sample {i} = {v}"))
            draws.append(row)
    seeds = [base.run.seed]
    if "seeds" in top:
        node = top["seeds"][1]
        seeds = value(node, "seeds")
        if (not isinstance(seeds, list) or not seeds
                or any(isinstance(x, bool) or not isinstance(x, int) or x < 0 for x in seeds)):
            raise err(node, "seeds", f"expected a non-empty list of integers >= 0, got {seeds!r}")
    comps = ["nric"]
    if "compensation" in top:
        from hil.run import check_compensation
        node = top["compensation"][1]
        if not isinstance(node, yaml.SequenceNode) or not node.value:
            raise err(node, "compensation", "expected a non-empty list of nric, none, dob, friction_ff")
        comps = []
        for n in node.value:
            try:
                comps.append(check_compensation(value(n, "compensation")))
            except ValueError as exc:
                raise err(n, "compensation", str(exc)) from None
    keys = tuple([k for k, _ in grid] + random_keys)
    points: list[Point] = []
    seen: dict[str, int] = {}
    walls: set[str] = set()
    combos = itertools.product(*[vals for _, vals in grid]) if grid else [()]
    for combo, draw, seed, comp in itertools.product(list(combos), draws, seeds, comps):
        ovs = tuple(fixed) + tuple(combo) + tuple(draw) + (Override("run.seed", seed, f"{file}: seeds {seed}"),)
        s = load_scenario(scen, ovs)
        ident = dataclasses.replace(s, source="")
        h = hashlib.sha256(json.dumps([flatten(ident), comp], sort_keys=True).encode()).hexdigest()[:12]
        idx = len(points)
        if h in seen:
            raise ConfigError(f"points {seen[h]} and {idx} are the same run ({', '.join(o.origin for o in ovs)}); "
                              "expected every point to differ", file)
        seen[h] = idx
        walls |= {fp.axis for fp in s.world.forces if fp.kind == "wall"}
        points.append(Point(idx, h, scen, ovs, {o.key: o.value for o in tuple(combo) + tuple(draw)}, seed, comp,
                            tuple("xyz"[:s.robot.task_dim]), s.run.duration_s))
    axes = max((p.axes for p in points), key=len)
    return Sweep(path, scen, keys, tuple(points), axes, tuple(a for a in "xyz" if a in walls))


def _text(v: Any) -> str:
    return json.dumps(v) if isinstance(v, (list, dict, str)) else str(v)


# --------------------------------------------------------------------------- one point (in a worker)

AXIS_FIELDS = (("k", "k"), ("k_desired", "k_desired"), ("k_error", "k_error"), ("d", "d"), ("d_error", "d_error"),
               ("m", "m"), ("r2", "r2"), ("rms_vs_ideal_m", "rms_error_vs_ideal_m"),
               ("stiffer_slope", "stiffer_slope"), ("slope_r2", "slope_r2"), ("stiffer_than_ideal", "stiffer_than_ideal"))
"""(row column suffix, field of hil.analysis' axis result)"""
Z_FIELDS = ("z_verdict", "z_coherence")
"""Row column suffixes of the axis' Z(jw) (hil.frequency.axis_impedance): its verdict
("impedance", "not an impedance", "undetermined") and the lowest coherence over its judged
lines (empty when no line was judged)."""
CONTACT_FIELDS = (("contact_force_mean_n", "mean_n"), ("contact_force_predicted_n", "predicted_n"),
                  ("contact_force_error", "error"), ("contact_force_peak_n", "peak_n"),
                  ("contact_force_rms_n", "rms_n"), ("contact_losses", "losses"))
"""(row column prefix, field of hil.analysis.contact_figures' axis result), suffixed _<axis>
for each wall axis of the sweep (``Sweep.contact_axes``)"""


def z_columns(frequency: dict | None) -> dict[str, Any]:
    """The Z_FIELDS of one axis from hil.analysis' ``frequency`` entry."""
    fr = frequency or {}
    coh = [ln["coherence"] for ln in fr.get("lines", ()) if ln.get("judged") and ln.get("coherence") is not None]
    return {"z_verdict": fr.get("verdict"), "z_coherence": round(min(coh), 4) if coh else None}


def run_point(task: dict, work_dir: str | Path) -> dict:
    """Run one point with ``hil run``'s code into ``work_dir``/<id>.mcap (its output text in
    <id>.out) and analyse it: the worker's part of a row (status, exit code, reason,
    identified values per axis, stuck axes, cycles, wall time)."""
    from hil.run import run_outcome
    work_dir = Path(work_dir)
    log, out_txt = work_dir / f"{task['id']}.mcap", work_dir / f"{task['id']}.out"
    t0 = time.monotonic()
    part: dict[str, Any] = {}
    with open(out_txt, "w") as fh, _redirect_fds(fh.fileno()):
        try:
            o = run_outcome(task["scenario"], bus=f"virtual:sweep-{task['id']}", mode="lockstep",
                            compensation=task["compensation"], out=str(log), quiet=True,
                            overrides=[Override(k, v, origin) for k, v, origin in task["overrides"]])
            status = ("interrupted" if o.reason.startswith("stopped by") else "ok") if o.exit_code == 0 else (
                "fault" if o.exit_code == 1 else "error")
            part = {"status": status, "exit_code": o.exit_code, "reason": o.reason}
            if status == "ok" and o.log is not None:
                from hil.analysis import analyze
                from logformat.reader import read_log
                r = analyze(read_log(o.log))
                part["cycles"] = r["cycles"]
                part["nric_resyncs"] = r.get("nric_resyncs")  # NRIC's nominal plant reset to the arm
                axes = (r.get("impedance") or {}).get("axes") or {}
                for a, v in axes.items():
                    for col, fld in AXIS_FIELDS:
                        part[f"{col}_{a}"] = v.get(fld)
                    part.update({f"{col}_{a}": x for col, x in z_columns(v.get("frequency")).items()})
                part["stuck"] = ";".join(a for a, v in axes.items() if v.get("stuck"))
                for a, v in ((r.get("contact") or {}).get("axes") or {}).items():
                    part.update({f"{col}_{a}": v.get(fld) for col, fld in CONTACT_FIELDS})
                if not axes:  # a finished run that the identification cannot use (e.g. too short): said in the row
                    note = (r.get("impedance") or {}).get("note", "no pose or wrench logged")
                    part["reason"] = f"{o.reason}; no impedance identified: {note}"
        except Exception as exc:  # noqa: BLE001 - a bug or bad input of this point: its row, not the sweep's end
            import traceback
            traceback.print_exc()
            part = {"status": "error", "exit_code": None, "reason": f"{type(exc).__name__}: {exc}"}
    part["wall_s"] = round(time.monotonic() - t0, 3)
    return part


class _redirect_fds:
    """File descriptors 1 and 2 into ``fd`` (the run's own prints, and its children's), restored after."""

    def __init__(self, fd: int):
        self.fd = fd

    def __enter__(self):
        sys.stdout.flush(), sys.stderr.flush()
        self.saved = [os.dup(1), os.dup(2)]
        os.dup2(self.fd, 1), os.dup2(self.fd, 2)

    def __exit__(self, *exc):
        sys.stdout.flush(), sys.stderr.flush()
        for fd, saved in zip((1, 2), self.saved):
            os.dup2(saved, fd)
            os.close(saved)


def _ray_point(task: dict, keep_log: bool) -> tuple[dict, dict[str, bytes]]:
    """A point on a Ray worker: run into a temporary directory, return the row part and the
    files' bytes (the driver writes them: the worker may be on another machine)."""
    with tempfile.TemporaryDirectory(prefix="hil-sweep-") as d:
        part = run_point(task, d)
        files = {}
        for p in Path(d).iterdir():
            if keep_log or p.suffix == ".out":
                files[p.name] = p.read_bytes()
    return part, files


# --------------------------------------------------------------------------- engines

class LocalEngine:
    """A process per point, forked from the driver (its imports already done), at most
    ``jobs`` at a time. A point whose process dies without a result is a ``lost`` row."""

    name = "local"

    def __init__(self, jobs: int | None):
        self.jobs = jobs or os.cpu_count() or 1
        self._running: dict = {}

    def describe(self) -> str:
        return f"local engine, {self.jobs} process{'es' if self.jobs != 1 else ''}"

    def slots(self) -> int:
        return self.jobs

    def run(self, tasks: list[dict], runs_dir: Path, keep_log: bool) -> Iterator[tuple[dict, dict]]:
        import multiprocessing as mp
        from multiprocessing.connection import wait
        import importlib
        for m in ("hil.run", "hil.analysis", "logformat.reader", "controller.daemon", "controller.launch", "sim_target.arm", "sim_target.inline"):
            importlib.import_module(m)  # imported once here, inherited by every forked point
        ctx = mp.get_context("fork")
        self._runs_dir = runs_dir
        pending = list(reversed(tasks))
        running = self._running
        try:
            while pending or running:
                while pending and len(running) < self.jobs:
                    task = pending.pop()
                    r, w = ctx.Pipe(duplex=False)
                    proc = ctx.Process(target=_local_child, args=(w, task, str(runs_dir)), name=f"hil-sweep-{task['id']}")
                    proc.start()
                    w.close()
                    running[r] = (proc, task, time.monotonic())
                for r in wait(list(running), timeout=1.0):
                    proc, task, t0 = running.pop(r)
                    try:
                        part = r.recv()
                    except (EOFError, OSError):
                        part = None
                    r.close()
                    proc.join()
                    if part is None:
                        code = proc.exitcode
                        how = (f"killed by {signal.Signals(-code).name}" if code is not None and code < 0
                               else f"exit {code}")
                        part = {"status": "lost", "exit_code": code, "wall_s": round(time.monotonic() - t0, 3),
                                "reason": f"the point's process died without a result ({how})"}
                    if not keep_log:
                        for suffix in (".mcap", ".out") if part["status"] in DONE else (".mcap",):
                            (runs_dir / f"{task['id']}{suffix}").unlink(missing_ok=True)
                    yield task, part
        finally:
            self.stop()

    def stop(self) -> None:
        """SIGTERM to every running point (their runs stop cleanly), wait for them, and
        delete their partial files (those points run again on a rerun)."""
        for proc, _, _ in self._running.values():
            if proc.is_alive():
                os.kill(proc.pid, signal.SIGTERM)
        for r, (proc, task, _) in list(self._running.items()):
            proc.join(30)
            if proc.is_alive():
                proc.kill()
                proc.join()
            r.close()
            for suffix in (".mcap", ".out"):
                (self._runs_dir / f"{task['id']}{suffix}").unlink(missing_ok=True)
        self._running.clear()


def _local_child(conn, task: dict, runs_dir: str) -> None:
    os.setpgid(0, 0)  # out of the terminal's process group: Ctrl-C reaches the driver, which stops us
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    conn.send(run_point(task, runs_dir))
    conn.close()


LOOPBACK = "127.0.0.1"
"""the address a local Ray cluster (``--engine ray`` without ``--address``) runs on"""
RAY_SINGLE_NODE_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
"""what keeps a local Ray cluster on loopback: Ray (2.x) turns 127.0.0.1, ``--node-ip-address``
and ``_node_ip_address`` included, into the machine's outward address whenever multi-node
clusters are enabled (``services.resolve_ip_for_localhost``); with them disabled, as Ray
does on Windows and macOS, the node and its workers bind and talk on 127.0.0.1 only. Read
when ``ray`` is first imported, so set before that; the workers inherit it."""


def _loopback(address: str) -> bool:
    """Whether a Ray address (``HOST:PORT``) is on this machine's loopback: a cluster there
    is a single-node one, which the driver must join on 127.0.0.1 too (RAY_SINGLE_NODE_ENV;
    else Ray dials the machine's outward address, where the head does not listen)."""
    host = address.rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host == "::1" or host.startswith("127.")


class RayEngine:
    """Each point a Ray task (``num_cpus=1``, no retries: a dead worker is that point's
    ``lost`` row) on the cluster at ``address``, or on a local cluster started here with
    ``jobs`` CPUs; with an address, ``jobs`` caps the points in flight."""

    name = "ray"

    def __init__(self, address: str | None, jobs: int | None):
        if not address or _loopback(address):  # this machine only: loopback (before ray's first import)
            if sys.modules.get("ray") is not None and os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") != "0":
                raise ValueError(f"--engine ray{' --address ' + address if address else ''}: ray was imported "
                                 "before the engine could keep it on 127.0.0.1 (hil.sweep.RAY_SINGLE_NODE_ENV)")
            os.environ.update(RAY_SINGLE_NODE_ENV)
        try:
            import ray
        except ImportError:
            raise ValueError(f"--engine ray: Ray is not installed; {RAY_INSTALL}") from None
        self.ray, self.address, self.jobs = ray, address, jobs
        root = Path(__file__).resolve().parent.parent
        kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if address:  # the cluster may be other machines: the job carries this checkout's code
            env = {"py_modules": [str(root / p) for p in PACKAGES], "excludes": ["__pycache__", "*.pyc"]}
            ray.init(address=address, runtime_env=env, **kw)
        else:  # this machine: the workers import this checkout in place (its compiled kernels cached)
            env = {"env_vars": {"PYTHONPATH": os.pathsep.join(
                [str(root)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))}}
            # on loopback only (RAY_SINGLE_NODE_ENV): its processes bind and talk on 127.0.0.1
            ray.init(address="local", num_cpus=jobs or os.cpu_count() or 1, runtime_env=env,
                     _node_ip_address=LOOPBACK, **kw)
            hosts = {n["NodeManagerAddress"] for n in ray.nodes()}
            if hosts != {LOOPBACK}:
                ray.shutdown()
                raise ValueError(f"--engine ray: the local cluster came up on {', '.join(sorted(hosts))}, "
                                   f"not {LOOPBACK} only; refusing to run on another address")
        self.remote = ray.remote(num_cpus=1, max_retries=0)(_ray_point)
        self._refs: dict = {}

    def describe(self) -> str:
        cpus = self.ray.cluster_resources().get("CPU", 0)
        where = f"cluster at {self.address}" if self.address else "a local cluster"
        hosts = sorted({n["NodeManagerAddress"] for n in self.ray.nodes() if n.get("Alive")})
        where += f" on {', '.join(hosts)}" if hosts else ""
        return f"ray engine, {where} with {cpus:g} CPUs" + (f", at most {self.jobs} in flight" if self.jobs else "")

    def slots(self) -> int:
        cpus = int(self.ray.cluster_resources().get("CPU", 1))
        return min(cpus, self.jobs) if self.jobs else cpus

    def run(self, tasks: list[dict], runs_dir: Path, keep_log: bool) -> Iterator[tuple[dict, dict]]:
        ray = self.ray
        pending = list(reversed(tasks))
        refs = self._refs
        cap = self.jobs or len(tasks)
        try:
            while pending or refs:
                while pending and len(refs) < cap:
                    task = pending.pop()
                    refs[self.remote.remote(task, keep_log)] = (task, time.monotonic())
                done, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
                for ref in done:
                    task, t0 = refs.pop(ref)
                    try:
                        part, files = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:  # our code raised outside run_point's guard
                        part, files = {"status": "error", "exit_code": None,
                                       "reason": f"{type(exc.cause).__name__}: {exc.cause}"}, {}
                    except ray.exceptions.RayError as exc:  # the worker died (kill -9, node lost, OOM)
                        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                        part, files = {"status": "lost", "exit_code": None,
                                       "reason": f"the point's Ray worker died without a result "
                                                 f"({type(exc).__name__}: {first})"}, {}
                    part.setdefault("wall_s", round(time.monotonic() - t0, 3))
                    for name, data in files.items():
                        if name.endswith(".out") and part["status"] in DONE and not keep_log:
                            continue
                        (runs_dir / name).write_bytes(data)
                    yield task, part
        finally:
            self.stop()

    def stop(self) -> None:
        for ref in list(self._refs):
            self.ray.cancel(ref, force=True)
        self._refs.clear()
        self.ray.shutdown()


def make_engine(name: str, jobs: int | None, address: str | None):
    if jobs is not None and jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    if name == "local":
        if address:
            raise ValueError("--address is for --engine ray (a Ray cluster to join)")
        return LocalEngine(jobs)
    if name == "ray":
        return RayEngine(address, jobs)
    raise ValueError(f"unknown engine {name!r}: expected local or ray")


# --------------------------------------------------------------------------- rows, files

def columns(sw: Sweep) -> list[str]:
    cols = ["index", "point", "scenario", *sw.keys, "seed", "compensation", "duration_s", "status", "exit_code",
            "reason"]
    for a in sw.axes:
        cols += [f"{c}_{a}" for c, _ in AXIS_FIELDS] + [f"{c}_{a}" for c in Z_FIELDS]
    cols += [f"{c}_{a}" for a in sw.contact_axes for c, _ in CONTACT_FIELDS]
    return cols + ["stuck", "cycles", "nric_resyncs", "wall_s", "log"]


def make_row(sw: Sweep, p: Point, part: dict, runs_dir: Path, out_dir: Path) -> dict:
    row = {c: None for c in columns(sw)}
    row.update({k: v for k, v in part.items() if k in row})
    row.update(index=p.index, point=p.id, scenario=Path(p.scenario).name if p.scenario not in scenario_names()
               else p.scenario, seed=p.seed, compensation=p.compensation, duration_s=p.duration_s, **p.values)
    log = runs_dir / f"{p.id}.mcap"
    row["log"] = str(log.relative_to(out_dir)) if log.exists() else None
    # a non-finite figure (e.g. the RMS of a log with null samples) is an empty cell, never
    # the end of the sweep at json.dumps(allow_nan=False)
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in row.items()}


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def write_results(out_dir: Path, cols: list[str], rows: list[dict]) -> None:
    """results.json (a list of objects) and results.csv (one line per point, the same keys),
    each replaced atomically."""
    rows = sorted(rows, key=lambda r: r["index"])
    js = json.dumps([{c: r.get(c) for c in cols} for r in rows], indent=1, allow_nan=False,
                    default=lambda x: None)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    for name, text in (("results.json", js), ("results.csv", buf.getvalue())):
        tmp = out_dir / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)


def read_done(out_dir: Path) -> dict[str, dict]:
    """Rows of an earlier run of the sweep into ``out_dir`` that are done, by point id."""
    p = out_dir / "results.json"
    if not p.exists():
        return {}
    try:
        rows = json.loads(p.read_text())
        return {r["point"]: r for r in rows if r.get("status") in DONE}
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{p}: cannot resume from it ({exc}); move it away or choose another --out") from None


# --------------------------------------------------------------------------- progress

class Progress:
    """One line on stderr: points done of all, failures, running, elapsed, ETA (rewritten in
    place on a terminal, a line per finished point otherwise)."""

    def __init__(self, total: int, skipped: int, slots: int = 1, stream=sys.stderr):
        self.total, self.done, self.failed = total, skipped, 0
        self.fresh, self.slots, self.walls = 0, max(1, slots), []
        self.t0 = time.monotonic()
        self.stream = stream
        self.tty = stream.isatty()

    def point(self, row: dict) -> None:
        self.done += 1
        self.fresh += 1
        if row.get("wall_s") is not None:
            self.walls.append(row["wall_s"])
        if row["status"] != "ok":
            self.failed += 1
            self._line(f"sweep: point {row['index']} ({row['point']}) {row['status']}: {row['reason']}", final=True)
        self._line(self.text(), final=not self.tty)

    def text(self) -> str:
        el = time.monotonic() - self.t0
        left = self.total - self.done
        # the points left, each the mean wall time of those run so far, over the points that run at once
        eta = sum(self.walls) / len(self.walls) * left / self.slots if self.walls else float("nan")
        width = 24
        fill = int(width * self.done / self.total) if self.total else width
        bar = "#" * fill + "-" * (width - fill)
        return (f"sweep: [{bar}] {self.done}/{self.total} points, {self.failed} failed, "
                f"{_hms(el)} elapsed, ETA {_hms(eta) if math.isfinite(eta) else '?'}")

    def _line(self, text: str, final: bool) -> None:
        if self.tty:
            self.stream.write("\r\x1b[K" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


# --------------------------------------------------------------------------- the driver

def sweep(sweep_file: str, *, engine: str = "local", jobs: int | None = None, address: str | None = None,
          out: str | None = None, logs: bool = True) -> int:
    """``hil sweep``: 0 when every point has a finished run's row (``ok`` or ``fault``), 1
    when some point was lost or failed to run (a rerun retries those), 130 on Ctrl-C."""
    from hil.run import ROOT
    sw = load_sweep(sweep_file)
    out_dir = Path(out) if out else ROOT / "logs" / f"sweep-{sw.file.stem}"
    runs_dir = out_dir / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    cols = columns(sw)
    done = read_done(out_dir)
    # the earlier rows with the point values as this sweep names them (the index may have moved)
    rows = {p.id: make_row(sw, p, done[p.id], runs_dir, out_dir) for p in sw.points if p.id in done}
    todo = [p for p in sw.points if p.id not in rows]
    ids = {p.id for p in sw.points}
    other = sum(1 for i in done if i not in ids)
    if other:
        print(f"sweep: {other} done rows in {out_dir / 'results.json'} are of points not in this sweep: left out "
              "of the results (their logs stay in runs/)", file=sys.stderr)
    eng = make_engine(engine, jobs, address)
    print(f"sweep: {len(sw.points)} points of {sw.file.name} ({len(rows)} already done in {out_dir}), "
          f"{eng.describe()}", file=sys.stderr, flush=True)
    write_results(out_dir, cols, list(rows.values()))
    prog = Progress(len(sw.points), len(rows), eng.slots())
    by_id = {p.id: p for p in sw.points}
    interrupted = False
    try:
        for task, part in eng.run([p.task() for p in todo], runs_dir, logs):
            p = by_id[task["id"]]
            row = make_row(sw, p, part, runs_dir, out_dir)
            rows[p.id] = row
            write_results(out_dir, cols, list(rows.values()))
            prog.point(row)
    except KeyboardInterrupt:
        interrupted = True
    prog.close()
    ordered = sorted(rows.values(), key=lambda r: r["index"])
    md = summary_markdown(sw, ordered)
    (out_dir / "summary.md").write_text(md)
    png = summary_plot(sw, ordered, out_dir / "summary.png")
    print(md)
    print(f"sweep: wrote {out_dir / 'results.csv'}, results.json, summary.md" + (", summary.png" if png else ""),
          file=sys.stderr)
    if interrupted:
        print(f"sweep: interrupted; {len(sw.points) - len(rows)} points not run (rerun the same command to resume)",
              file=sys.stderr)
        return 130
    bad = [r for r in ordered if r["status"] not in DONE]
    if len(rows) < len(sw.points) or bad:
        print(f"sweep: {len(bad)} points did not finish a run (lost or error); rerun the same command to retry them",
              file=sys.stderr)
        return 1
    return 0


# --------------------------------------------------------------------------- summary

def _fmt(v: Any, p: int = 1) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{p}f}"
    return _text(v) if not isinstance(v, str) else v


def summary_markdown(sw: Sweep, rows: list[dict]) -> str:
    """The Markdown table: one line per point (identified K error per axis in %, RMS
    against the ideal in mm, stiffer-than-ideal), failures with their reasons."""
    head = ["#", *sw.keys, "seed", "compensation", "status"]
    for a in sw.axes:
        head += [f"K_{a} err [%]", f"RMS_{a} [mm]", f"stiffer_{a}"]
    lines = [f"# Sweep {sw.file.name}: {sw.scenario if sw.scenario in scenario_names() else Path(sw.scenario).name}", "",
             f"{len(rows)} of {len(sw.points)} points have rows; "
             f"{sum(r['status'] == 'ok' for r in rows)} ok. K err: identified k against the desired K "
             "(least squares, `hil inspect`); RMS: against the ideal impedance (5); stiffer: the signed slope "
             "ratio of `hil inspect` (the ideal's force-displacement slope over the arm's: > 1 stiffer than "
             "asked, < 0 the wrong way); stuck: did not move.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["index"]), *[_fmt(r.get(k), 4) for k in sw.keys], str(r["seed"]), r["compensation"], r["status"]]
        stuck = (r.get("stuck") or "").split(";")
        for a in sw.axes:
            if a in stuck:
                cells += ["stuck", _fmt(None if r.get(f"rms_vs_ideal_m_{a}") is None
                                        else 1000 * r[f"rms_vs_ideal_m_{a}"], 2), "stuck"]
                continue
            e, rms = r.get(f"k_error_{a}"), r.get(f"rms_vs_ideal_m_{a}")
            cells += [_fmt(None if e is None else 100 * e), _fmt(None if rms is None else 1000 * rms, 2),
                      _fmt(r.get(f"stiffer_slope_{a}"), 2)]
        lines.append("| " + " | ".join(cells) + " |")
    bad = [r for r in rows if r["status"] != "ok"]
    if bad:
        lines += ["", "## Points without a result", ""]
        lines += [f"- {r['index']} ({r['point']}): {r['status']}: {r['reason']}" for r in bad]
    return "\n".join(lines) + "\n"


def summary_plot(sw: Sweep, rows: list[dict], path: Path) -> Path | None:
    """summary.png: the identified-K error per axis against each swept key (a row of panels
    per key), one line per compensation: at each value of the key, the mean over the seeds
    of each seed's mean over the other keys, the band from the lowest to the highest seed.
    Stuck axes and failed points are left out. Without swept keys: against compensation."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    ok = [r for r in rows if r["status"] == "ok"]
    if not ok:
        return None
    keys = list(sw.keys) or ["compensation"]
    comps = list(dict.fromkeys(p.compensation for p in sw.points))
    fig, axs = plt.subplots(len(keys), len(sw.axes), figsize=(4.2 * len(sw.axes), 3.2 * len(keys)), squeeze=False)
    for ki, key in enumerate(keys):
        vals = list(dict.fromkeys(_text(p.values.get(key, p.compensation)) for p in sw.points))
        numeric = key != "compensation" and all(
            isinstance(p.values.get(key), (int, float)) and not isinstance(p.values.get(key), bool) for p in sw.points)
        xs = {v: (float(v) if numeric else i) for i, v in enumerate(vals)}
        for ai, a in enumerate(sw.axes):
            ax = axs[ki][ai]
            for comp in comps:
                pts = []
                for v in vals:
                    per_seed = {}
                    for r in ok:
                        e = r.get(f"k_error_{a}")
                        rv = _text(r.get(key)) if key != "compensation" else _text(r["compensation"])
                        if r["compensation"] == comp and rv == v and e is not None:
                            per_seed.setdefault(r["seed"], []).append(100 * e)
                    if per_seed:
                        means = [float(np.mean(x)) for x in per_seed.values()]
                        pts.append((xs[v], float(np.mean(means)), min(means), max(means)))
                if not pts:
                    continue
                pts.sort()
                x, m, lo, hi = (np.array(c) for c in zip(*pts))
                label = {"nric": "with NRIC", "none": "impedance control alone"}.get(comp, comp)
                line, = ax.plot(x, m, marker="o", label=label)
                ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
            ax.axhline(0.0, color="0.6", linewidth=0.8)
            ax.set_xlabel(key)
            ax.set_ylabel(f"K_{a} error [%]")
            if not numeric:
                ax.set_xticks(list(xs.values()), vals, rotation=20, fontsize=8)
            ax.grid(alpha=0.3)
            if ki == 0 and ai == 0:
                ax.legend(fontsize=8)
    fig.suptitle(f"{sw.file.name}: identified K error (band: spread over seeds)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
