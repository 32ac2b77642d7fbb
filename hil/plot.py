"""``hil inspect --plot OUT.png``: the paper's kind of figure (Fig. 3 / 5).

Per task axis: force against displacement, the actual behaviour against the ideal
impedance (5) driven by the same measured force (constant Lambda), and below it the
displacement over time. Several logs (e.g. with and without NRIC) are overlaid, each
labelled "with NRIC" or "impedance control alone" (and its file's name when two runs
would read alike). The ideal is a dashed black line drawn beneath the measured curves
(lower z-order), so that a measured curve lying on the ideal stays visible.
matplotlib with the non-interactive Agg backend (no display needed).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import logformat as lf
from hil.analysis import AXES, compensation_label, ideal_response, lambda_diag, pose_series, run_info
from logformat.reader import Log


IDEAL_STYLE, IDEAL_Z, MEASURED_Z = "k--", 2, 3
"""the ideal: dashed black, beneath the measured curves"""


def plot_logs(logs: list[Log], out: str | Path) -> tuple[Path, list[tuple[str, str, int, list]]]:
    """Write the PNG; returns it and, per subplot, (x label, y label, number of curves,
    [(legend label, line style, z-order) per curve])."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    infos = [run_info(lg) for lg in logs]
    first = infos[0]
    K, D = first.need("stiffness"), first.need("damping")
    dt = first.period_s
    k = len(K)
    fig, axs = plt.subplots(2, k, figsize=(5 * k, 8), squeeze=False)
    kinds = [compensation_label(info.nric) for info in infos]
    for j, log in enumerate(logs):
        if not log.messages.get(lf.EE_POSE.name):
            continue
        t, E, V, F = pose_series(log)
        s0 = min(len(t) - 1, int(first.tare_s / dt))
        label = kinds[j] if kinds.count(kinds[j]) == 1 else f"{kinds[j]} ({log.path.stem})"
        q0 = np.array(log.messages[lf.ARM_MEASURED.name][0][1]["q"])
        lam = lambda_diag(infos[j], q0)
        for i in range(k):
            ax = axs[0][i]
            ax.plot(E[s0:, i] * 1000, F[s0:, i], lw=1.0, zorder=MEASURED_Z, label=f"measured, {label}")
            if lam is not None and j == 0:
                x_id = ideal_response(F[s0:, i], float(lam[i]), D[i], K[i], dt, E[s0, i], V[s0, i])
                ax.plot(x_id * 1000, F[s0:, i], IDEAL_STYLE, lw=1.4, alpha=0.7, zorder=IDEAL_Z,
                        label="ideal impedance (5)")
            axs[1][i].plot(t, E[:, i] * 1000, lw=1.0, zorder=MEASURED_Z, label=f"measured, {label}")
            if lam is not None and j == 0:
                axs[1][i].plot(t[s0:], x_id * 1000, IDEAL_STYLE, lw=1.4, alpha=0.7, zorder=IDEAL_Z, label="ideal (5)")
    for i in range(k):
        axs[0][i].set_xlabel(f"displacement e_{AXES[i]} [mm]")
        axs[0][i].set_ylabel(f"force f_{AXES[i]} [N]")
        axs[0][i].set_title(f"{AXES[i]}: K = {K[i]:g} N/m, D = {D[i]:g} N s/m")
        axs[0][i].grid(True, alpha=0.3)
        axs[0][i].legend(fontsize=7)
        axs[1][i].set_xlabel("time [s]")
        axs[1][i].set_ylabel(f"e_{AXES[i]} [mm]")
        axs[1][i].grid(True, alpha=0.3)
        axs[1][i].legend(fontsize=7)
    fig.suptitle(f"{first.name}: actual against ideal impedance behaviour")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=80)
    axes = [(a.get_xlabel(), a.get_ylabel(), len(a.lines),
             [(ln.get_label(), ln.get_linestyle(), ln.get_zorder()) for ln in a.lines]) for row in axs for a in row]
    plt.close(fig)
    return out, axes
