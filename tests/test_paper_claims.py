"""The paper's headline claims as regression tests: short lock-step runs of the shipped
scenarios through ``hil run``'s own code, judged by ``hil reproduce``'s own acceptance.

- planar-friction and lwa3-sinusoid: with NRIC the identified K and D within 10% on every axis;
  impedance control alone at least 1.5x stiffer than asked by the signed force-displacement
  slope on the friction axes (hil.reproduce.FRICTION_AXES), a stuck axis never a pass;
- planar-ideal: K and D within 3% with and without NRIC;
- the L2 gain (25) on the NRIC run's log with w from (20) and the sim's truth (the true
  friction, the drives' torque, the true force and the true plant against the nominal
  model), and broken by a mutant whose nominal plant is integrated without tau_ext (which
  the residual of (19) cannot see);
- the passivity (38)-(39) on the log of an NRIC run with the passive impedance law
  (``--set controller.passive=true``), and broken by a mutant whose tau_a has the wrong sign;
- the passivity at the physical port (the operator's supply int f . pdot against the real
  arm's storage) on the same two logs;
- the friction_ff baseline on the LWA3's x, whose least squares read a negative K, is "not an
  impedance" in frequency (hil.frequency).

The six runs (the three short ones of the L2 and passivity checks, and the friction_ff
baseline's LWA3 run of the impedance-in-frequency check) are shared by module-scoped
fixtures and run two at a time (the machine has two cores). Durations are the shortest at which the figures are stable over the
identification windows (lwa3 x has a 0.08 Hz component: 12.5 s period).
"""
from __future__ import annotations

from pathlib import Path

import pytest

from helpers import map_in_spawned_workers
from hil.analysis import analyze
from logformat.reader import read_log
from hil.reproduce import FRICTION_AXES, STIFFER_MIN, acceptance
from nric_balance import Trajectory, l2_gain_25, passivity_39

DURATION_S = {"planar-friction": 12.0, "lwa3-sinusoid": 16.0, "planar-ideal": 6.0}


MUTANT_GAIN = -1.0
"""The passivity mutant: NRIC with tau_a at this multiple of (24) (the wrong sign)."""

PASSIVE = ("controller.passive=true",)
"""The passive impedance law of paper II-D (Coriolis terms not cancelled): the passivity runs."""

PASSIVE_S, PASSIVE_MUTANT_S = 6.0, 1.5
"""Simulated length of the passivity run and of its mutant's (tau_a of the wrong sign runs
away within tens of cycles once the force starts at 0.5 s)."""


FRICTION_FF_S = 30.0
"""The friction_ff baseline's LWA3 run: the scenario's own length, where the least squares
read the K_x = -80.1 N/m of docs/RESULTS.md."""


def _mutant_factory(model, gain: float = MUTANT_GAIN, overrides=()):
    """ImpedanceController whose tau_a is ``gain`` x (24) (and consistently so for the
    anti-windup): the controller a wrong gain or sign in the implementation would be."""
    from controller.api import Command
    from controller.nric import ImpedanceController
    from scenario import load_scenario

    class Mutant(ImpedanceController):
        def compute(self, meas, period_s):
            cmd, it = super().compute(meas, period_s)
            cmd = Command(cmd.tau_c + gain * cmd.tau_a, cmd.tau_c, gain * cmd.tau_a)
            self._last = cmd
            return cmd, it
    return Mutant.from_config(load_scenario("planar-friction", overrides).controller, model)


def _no_tau_ext_factory(model):
    """ImpedanceController whose nominal plant (18) is integrated without tau_ext = J(q_N)^T
    f: tau_a is still (24) of the state it sees, so the residual of (19) cannot tell."""
    from controller.nric import ImpedanceController
    from scenario import load_scenario

    class Mutant(ImpedanceController):
        def _advance_nominal(self, u, force, period_s):
            super()._advance_nominal(u, 0.0 * force, period_s)
    return Mutant.from_config(load_scenario("planar-friction").controller, model)


def _one_run(args: tuple[str, bool | str, str, float]) -> int:
    import functools

    from hil.run import run
    name, nric, out, duration = args
    if nric == "mutant":
        return run(name, bus="virtual:claims-mutant", controller=_no_tau_ext_factory, mode="lockstep", out=out,
                   duration=duration, quiet=True, force=True)
    if nric == "passive-mutant":
        return run(name, bus="virtual:claims-passive-mutant", overrides=PASSIVE, mode="lockstep", out=out,
                   controller=functools.partial(_mutant_factory, gain=-1.0, overrides=PASSIVE),
                   duration=duration, quiet=True, force=True)
    if nric == "friction_ff":
        return run(name, bus="auto", compensation="friction_ff", mode="lockstep", out=out, duration=duration,
                   quiet=True, force=True)
    if nric == "passive":
        return run(name, bus="auto", nric=True, overrides=PASSIVE, mode="lockstep", out=out, duration=duration,
                   quiet=True, force=True)
    return run(name, bus="auto", nric=nric, mode="lockstep", out=out, duration=duration, quiet=True, force=True)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[tuple[str, bool | str], Path]:
    """{(scenario, nric): log path} of the six runs and the mutant's (one pool for the module)."""
    tmp = tmp_path_factory.mktemp("claims")
    jobs = [(name, nric, str(tmp / f"{name}-{int(nric)}.mcap"), d)
            for name, d in DURATION_S.items() for nric in (True, False)]
    jobs.append(("planar-friction", "mutant", str(tmp / "planar-friction-mutant.mcap"), 6.0))
    jobs.append(("lwa3-sinusoid", "friction_ff", str(tmp / "lwa3-sinusoid-friction_ff.mcap"), FRICTION_FF_S))
    jobs.append(("planar-friction", "passive", str(tmp / "planar-friction-passive.mcap"), PASSIVE_S))
    jobs.append(("planar-friction", "passive-mutant", str(tmp / "planar-friction-passive-mutant.mcap"),
                 PASSIVE_MUTANT_S))
    jobs.sort(key=lambda j: -j[3])  # the longest first: the pool's two workers end together
    rcs = map_in_spawned_workers(_one_run, jobs)
    for job, rc in zip(jobs, rcs):
        # the passivity mutant runs away until the safety chain stops it (exit 1, a fault;
        # its log is complete up to there); every other run ends cleanly
        assert rc == 0 or (job[1] == "passive-mutant" and rc == 1), f"hil run {job[0]} ({job[1]}) exited {rc}"
    return {(name, nric): Path(path) for name, nric, path, _ in jobs}


@pytest.fixture(scope="module")
def analyses(logs) -> dict[tuple[str, bool], dict]:
    """{(scenario, nric): analyze(log)} of the six runs."""
    return {key: analyze(read_log(path)) for key, path in logs.items() if isinstance(key[1], bool)}


def trajectory_of_log(log, scenario: str, max_s: float, overrides=()):
    """(the nric_balance.Trajectory of a closed-loop log (logformat.reader.read_log) over its
    first ``max_s``, the scenario): the real state from the sim's truth (``/sim/truth`` q,
    dq), the nominal plant (``/arm/nominal`` q, dq, resyncs), the torques (``/arm/command``
    tau: sent, tau_a), the force the controller used (``/ee/wrench``: the tared base-frame
    force the daemon hands the controller and records), cycle by cycle."""
    import numpy as np

    import logformat as lf
    from scenario import load_scenario
    s = load_scenario(scenario, overrides)
    by_cycle = [{m["cycle"]: m for _, m in log.messages[topic.name]}
                for topic in (lf.SIM_TRUTH, lf.ARM_NOMINAL, lf.ARM_COMMAND, lf.EE_WRENCH)]
    truth, nominal, command, wrench = by_cycle
    cycles = sorted(set.intersection(*(set(d) for d in by_cycle)))
    assert cycles and cycles == list(range(cycles[0], cycles[0] + len(cycles))), "cycles missing from the log"
    cycles = cycles[:int(round(max_s * s.run.rate_hz))]
    # the truth of [k, k+1] (sim_target.arm: a record holds q, dq at its SYNC, the force
    # applied over the interval after it, the friction at the interval's end): the rigid
    # body received eta x the command that acted (computed a period before, the drives'
    # gear efficiency; their current loop taken as instantaneous) minus the friction,
    # averaged over the interval's two ends
    eta = np.array([d.efficiency for d in s.plant.drives]) if s.plant.drives else 1.0
    fric = lambda c: np.array(truth[c]["tau_friction"], float)  # noqa: E731

    def tau_joint(i: int, c: int) -> np.ndarray:
        sent = np.array(command[cycles[i - 1]]["tau"], float) if i else np.zeros(len(truth[c]["q"]))
        return eta * sent - 0.5 * (fric(cycles[i - 1]) + fric(c)) if i else -fric(c)
    rows = [(truth[c]["q"], truth[c]["dq"], nominal[c]["q"], nominal[c]["dq"], command[c]["tau"],
             command[c]["tau_a"], wrench[c]["force"], nominal[c]["resyncs"], tau_joint(i, c), truth[c]["f_ext"])
            for i, c in enumerate(cycles)]
    return Trajectory.from_rows(1.0 / s.run.rate_hz, rows), s


def real_arm_of(s):
    """The true plant's rigid body as (19) sees it: link masses x plant.mass_scale, the
    drives' reflected rotor inertia N^2 J_m (friction and motor are in w)."""
    from controller.nominal_model import NominalModel
    return NominalModel(s.robot.urdf_path, s.robot.task_dim, gravity=s.robot.gravity, mass_scale=s.plant.mass_scale,
                        armature=[d.gear_ratio ** 2 * d.rotor_inertia for d in s.plant.drives])


def nominal_of(s):
    """The controller's nominal model as the daemon builds it (the scenario's controller.nominal)."""
    from controller.nominal_model import NominalModel
    c = s.controller
    return NominalModel(s.robot.urdf_path, s.robot.task_dim, gravity=s.robot.gravity,
                        mass_scale=c.nominal.mass_scale, armature=c.nominal.armature)


def l2_gain_of_log(path: Path, scenario: str, max_s: float = 6.0) -> tuple[dict, float]:
    """(nric_balance.l2_gain_25 on a closed-loop log from its second cycle (the tau_a that
    acted in the first is the log's), |x(0)|): x_RN from the sim's truth against the
    nominal plant, tau_a from ``/arm/command``, Q (31) and R (28) with the scenario's
    configured gains, w from (20) with the truth of each interval (trajectory_of_log) and
    the true plant's rigid body (real_arm_of) against the controller's nominal model; over
    the first ``max_s`` of the log (the mutant's length)."""
    import numpy as np
    tr, s = trajectory_of_log(read_log(path), scenario, max_s)
    n = s.controller.nric
    b = l2_gain_25(tr, np.array(n.k_p), np.array(n.k_aux), n.gamma, real_arm_of(s), nominal_of(s), start=1)
    return b, tr.x0()


def passivity_of_log(path: Path, scenario: str, max_s: float, overrides=PASSIVE) -> tuple[dict, object]:
    """(nric_balance.passivity_39 on a closed-loop log, the Trajectory): s from the sim's
    truth against the logged nominal plant, w rebuilt from (19) with the true plant's M_R,
    C_R (real_arm_of) and the logged tau_a that acted, tau_ext = J(q_N)^T f with the logged
    force the controller used, S_DN with the controller's own nominal model (the
    scenario's controller.nominal, as the daemon builds it), K and the logged p_D
    (``/ee/task``); up to the first resync."""
    import numpy as np

    import logformat as lf
    log = read_log(path)
    tr, s = trajectory_of_log(log, scenario, max_s, overrides)
    c = s.controller
    nominal = nominal_of(s)
    p_d = {tuple(m["position_desired"]) for _, m in log.messages[lf.EE_TASK.name]}
    assert len(p_d) == 1, f"p_D moved during the run: {sorted(p_d)[:3]}"
    tr = tr.until_first_resync()
    return passivity_39(tr, np.array(c.nric.k_p), real_arm_of(s), nominal, np.array(c.impedance.stiffness),
                        np.array(p_d.pop())), tr


def test_l2_gain_25_on_the_closed_loop_log(logs):
    """(25) on the planar-friction run with NRIC, w from (20) with the sim's truth, x(0) = 0:
    the loop is the system (18)-(20) (w from (20) explains the logged difference dynamics:
    mismatch under L2_MISMATCH_MAX, whose margin tests/test_control_law.py states), the
    bound holds and is not loose (lhs over 0.3 rhs, as there). The mutant (its nominal plant
    integrated without tau_ext, tau_a still (24) of what it sees) is caught: its loop is not
    (18)-(20) (mismatch 1.6 against ~1e-2 on the correct run), while the residual of (19)
    alone would have passed it. (Its bound with w from (20) happens to hold on this arm:
    stiction holds the real arm near the nominal plant that does not feel the force; in the
    loop of tests/test_control_law.py, without stiction, it is broken too.)"""
    from test_control_law import L2_MISMATCH_MAX
    b, x0 = l2_gain_of_log(logs[("planar-friction", True)], "planar-friction")
    assert x0 < 1e-12, x0
    assert b["mismatch"] <= L2_MISMATCH_MAX, b
    assert 0.3 * b["rhs"] < b["lhs"] <= b["rhs"], b
    m, _ = l2_gain_of_log(logs[("planar-friction", "mutant")], "planar-friction")
    assert m["mismatch"] > L2_MISMATCH_MAX, m
    assert m["lhs"] <= m["rhs_19"], m  # what the residual of (19) alone would have passed


def test_passivity_39_on_the_closed_loop_log(logs):
    """(38)-(39) on the planar-friction run with NRIC and the passive law (10), w from the
    sim's truth, tau_ext from the logged force, x(0) = 0 (so S_o(0) = 0), no resync: S_o(t)
    - S_o(0) <= int (w^T s + tau_ext^T dq_N) dt at every t within the discretisation
    tolerance (the derivation: tests/test_control_law.py, test_passivity_39_of_the_
    controllers_own_code). The same check on the mutant (tau_a of the wrong sign, same
    passive law) is broken by more than 100 times that tolerance before its first resync."""
    b, tr = passivity_of_log(logs[("planar-friction", "passive")], "planar-friction", PASSIVE_S)
    assert tr.x0() < 1e-12 and b["s0"] < 1e-12, (tr.x0(), b)
    assert tr.resyncs[-1] == 0 and b["rows"] == round(PASSIVE_S * 1000), b  # the whole run, no resync
    assert b["res_rn"] + b["res_dn"] < 0.5 * b["tol"], b
    assert b["gap"] <= b["tol"] and b["lhs"] <= b["rhs"], b
    assert b["d_s_dn"] > 0 and b["gross"] > 100 * b["tol"], b  # the storage moved
    m, tr_m = passivity_of_log(logs[("planar-friction", "passive-mutant")], "planar-friction", PASSIVE_MUTANT_S)
    assert tr_m.x0() < 1e-12 and m["rows"] > 10, (tr_m.x0(), m)
    assert m["gap"] > 100 * m["tol"] and m["gap"] > m["res_rn"] + m["res_dn"], m


def port_balance_of_log(path: Path, scenario: str, max_s: float, overrides=PASSIVE) -> dict:
    """nric_balance.port_balance on a closed-loop log: the real arm's state (``/sim/truth``
    q, dq) with the true plant's rigid body (real_arm_of), the true force over each interval
    (``/sim/truth`` f_ext), K and the logged p_D (``/ee/task``)."""
    import numpy as np

    import logformat as lf
    from nric_balance import port_balance
    log = read_log(path)
    tr, s = trajectory_of_log(log, scenario, max_s, overrides)
    p_d = {tuple(m["position_desired"]) for _, m in log.messages[lf.EE_TASK.name]}
    assert len(p_d) == 1, f"p_D moved during the run: {sorted(p_d)[:3]}"
    return port_balance(tr.q_r, tr.dq_r, tr.f_ext, real_arm_of(s), np.array(s.controller.impedance.stiffness),
                        np.array(p_d.pop()))


def test_passivity_at_the_physical_port_on_the_closed_loop_log(logs):
    """Passivity at the physical port on the logs of the passivity runs: the operator's
    supply int f . pdot (the truth's force and the real arm's motion) against the storage
    1/2 dq_R^T M_R dq_R + 1/2 e_R^T K e_R of the real arm. With NRIC and the passive law the
    storage never exceeds the supply, within PORT_REL_TOL of the gross supply (the sampled
    law's energy, tests/test_control_law.py; here the damping and the friction dissipate
    most of what the operator supplies). The mutant (tau_a of the wrong sign) stores more
    than 10 times its gross supply that nobody supplied: the controller drives the arm."""
    from test_control_law import PORT_REL_TOL
    b = port_balance_of_log(logs[("planar-friction", "passive")], "planar-friction", PASSIVE_S)
    assert b["rows"] == round(PASSIVE_S * 1000) and b["supplied"] > 0.1, b  # the operator did work
    assert b["gap"] <= PORT_REL_TOL * b["gross"], b
    m = port_balance_of_log(logs[("planar-friction", "passive-mutant")], "planar-friction", PASSIVE_MUTANT_S)
    assert m["gap"] > 10 * m["gross"], m


def test_friction_ff_lwa3_x_is_not_an_impedance(logs):
    """The friction_ff baseline on the LWA3's x (operator spring 400 N/m, stick-slip): the
    least squares read a negative K (the -80 N/m that docs/RESULTS.md once quoted as a
    stiffness) with a poor R^2; in frequency it is "not an impedance", and hil inspect's
    text shows the reason, not the number."""
    from hil.inspect import format_text
    r = analyze(read_log(logs[("lwa3-sinusoid", "friction_ff")]))
    x = r["impedance"]["axes"]["x"]
    assert x["k"] < 0 and x["r2"] < 0.8, x
    assert x["frequency"]["verdict"] == "not an impedance", x["frequency"]
    line = next(ln for ln in format_text(r).splitlines() if ln.startswith("    x:"))
    assert "not an impedance" in line and f"{x['k']:.2f}" not in line, line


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
    moved = {"stuck": None, "k": 50.0, "k_error": 0.0, "d": 30.0, "d_error": 0.0, "r2": 0.99, "k_desired": 50.0,
             "d_desired": 30.0, "rms_error_vs_ideal_m": 0.0001, "stiffer_slope": 1.0}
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


def test_seed_spread_counts_a_stuck_axis_as_stuck():
    """hil reproduce's spread over seeds: a stuck axis is counted, its slope (the bristles'
    deflection against the force, ~1e6) never shown as a figure."""
    from hil.reproduce import _add_seed
    d = {"k": [], "stiffer_slope": [], "stuck": 0, "runs": 0}
    _add_seed(d, {"stuck": True, "k": None, "stiffer_slope": 8.0e5})
    _add_seed(d, {"stuck": False, "k": 49.5, "stiffer_slope": 1.01})
    assert d == {"k": [49.5], "stiffer_slope": [1.01], "stuck": 1, "runs": 2}
