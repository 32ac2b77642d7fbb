"""The paper's headline claims as regression tests: short lock-step runs of the shipped
scenarios through ``hil run``'s own code, judged by ``hil reproduce``'s own acceptance.

- planar-friction and lwa3-sinusoid: with NRIC the identified K within 10% on every axis;
  impedance control alone at least 1.5x stiffer than asked by the signed force-displacement
  slope on the friction axes (hil.reproduce.FRICTION_AXES), a stuck axis never a pass;
- planar-ideal: K within 3% with and without NRIC.

The six runs are shared by module-scoped fixtures and run two at a time (the machine has
two cores). Durations are the shortest at which the figures are stable over the
identification windows (lwa3 x has a 0.08 Hz component: 12.5 s period).
"""
from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from hil.analysis import analyze
from hil.mcaplog import read_log
from hil.reproduce import FRICTION_AXES, STIFFER_MIN, acceptance

DURATION_S = {"planar-friction": 12.0, "lwa3-sinusoid": 16.0, "planar-ideal": 6.0}


def _one_run(args: tuple[str, bool, str, float]) -> int:
    from hil.run import run
    name, nric, out, duration = args
    return run(name, bus="auto", nric=nric, mode="lockstep", out=out, duration=duration, quiet=True, force=True)


@pytest.fixture(scope="module")
def analyses(tmp_path_factory) -> dict[tuple[str, bool], dict]:
    """{(scenario, nric): analyze(log)} of the six runs (one pool for the module)."""
    tmp = tmp_path_factory.mktemp("claims")
    jobs = [(name, nric, str(tmp / f"{name}-{int(nric)}.mcap"), d)
            for name, d in DURATION_S.items() for nric in (True, False)]
    jobs.sort(key=lambda j: -j[3])  # the longest first: the pool's two workers end together
    ctx = mp.get_context("spawn")  # no fork of the test process (threads of numba, mcap)
    env_before = os.environ.get("PYTHONPATH")
    root = str(Path(__file__).resolve().parents[1])  # the workers import this checkout's code
    os.environ["PYTHONPATH"] = root + (os.pathsep + env_before if env_before else "")
    try:
        with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
            rcs = list(pool.map(_one_run, jobs))
    finally:
        if env_before is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = env_before
    for job, rc in zip(jobs, rcs):
        assert rc == 0, f"hil run {job[0]} ({'NRIC' if job[1] else 'no NRIC'}) exited {rc}"
    return {(name, nric): analyze(read_log(path)) for name, nric, path, _ in jobs}


def _failed(checks: list[tuple[str, bool]]) -> list[str]:
    return [text for text, ok in checks if not ok]


@pytest.mark.parametrize("name", ["planar-friction", "lwa3-sinusoid", "planar-ideal"])
def test_paper_acceptance_holds(analyses, name):
    checks = acceptance(name, analyses[(name, True)], analyses[(name, False)])
    assert checks, "no acceptance check ran"
    assert not _failed(checks), "\n".join(_failed(checks))


@pytest.mark.parametrize("name", ["planar-friction", "lwa3-sinusoid"])
def test_impedance_alone_is_stiffer_by_the_signed_slope(analyses, name):
    """The claim itself, read off the analysis (not the acceptance's text): every friction
    axis moved (not stuck) and its slope ratio is >= 1.5 without NRIC and within 10% of 1
    with it."""
    for ax in FRICTION_AXES[name]:
        off = analyses[(name, False)]["impedance"]["axes"][ax]
        on = analyses[(name, True)]["impedance"]["axes"][ax]
        assert not off.get("stuck"), f"{name} {ax} without NRIC did not move: the claim is unmeasured"
        assert off["stiffer_slope"] >= STIFFER_MIN, (name, ax, off["stiffer_slope"])
        assert abs(on["stiffer_slope"] - 1) <= 0.10, (name, ax, on["stiffer_slope"])


@pytest.mark.parametrize("name", ["planar-friction", "lwa3-sinusoid"])
def test_acceptance_fails_on_impedance_control_alone(analyses, name):
    """The NRIC checks would fail if the controller did not compensate: given the run
    without NRIC in NRIC's place, the acceptance misses (so the test above can fail)."""
    off = analyses[(name, False)]
    checks = acceptance(name, off, off)
    assert any(t.startswith("NRIC: K_") for t in _failed(checks)), checks


def test_a_stuck_axis_is_never_a_pass():
    """A stuck axis (no motion: nothing measured) fails the stiffening check and NRIC's."""
    ax = {"stuck": True, "k": None, "k_error": None, "k_desired": 50.0, "d_desired": 30.0,
          "rms_error_vs_ideal_m": 0.01, "stiffer_slope": None}
    moved = {"stuck": None, "k": 50.0, "k_error": 0.0, "r2": 0.99, "k_desired": 50.0, "d_desired": 30.0,
             "rms_error_vs_ideal_m": 0.0001, "stiffer_slope": 1.0}
    off = {"impedance": {"axes": {"x": ax, "y": dict(moved, stiffer_slope=3.0, rms_error_vs_ideal_m=0.01)}}}
    on = {"impedance": {"axes": {"x": moved, "y": moved}}}
    failed = _failed(acceptance("planar-friction", on, off))
    assert len(failed) == 1 and "x stuck" in failed[0], failed
    failed = _failed(acceptance("planar-friction", {"impedance": {"axes": {"x": ax, "y": moved}}},
                                {"impedance": {"axes": {"x": dict(moved, stiffer_slope=3.0, rms_error_vs_ideal_m=0.01),
                                                        "y": dict(moved, stiffer_slope=3.0, rms_error_vs_ideal_m=0.01)}}}))
    assert any("x stuck" in t and t.startswith("NRIC") for t in failed), failed


def test_softer_is_not_stiffer():
    """The sign counts: an axis that reads softer than asked (or moves against the force)
    misses the stiffening check, however far its least-squares K is from the desired."""
    base = {"stuck": None, "k": 298.9, "k_error": -0.70, "r2": 0.5, "k_desired": 1000.0, "d_desired": 300.0,
            "rms_error_vs_ideal_m": 0.006}
    on = {"impedance": {"axes": {ax: dict(base, k=1000.0, k_error=0.0, rms_error_vs_ideal_m=1e-5)
                                 for ax in "xy"}}}
    for sr in (0.3, -2.0, 1.49):
        off = {"impedance": {"axes": {ax: dict(base, stiffer_slope=sr) for ax in "xy"}}}
        failed = _failed(acceptance("planar-friction", on, off))
        assert len([t for t in failed if "stiffer than asked" in t]) == 2, (sr, failed)
