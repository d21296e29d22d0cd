"""Pictures of a run in the paper's Fig. 3/4 layout (tracking, error, command, pressures, estimates), and
`hil doctor`'s wake-up lateness histogram."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

__all__ = ["THETA_LABELS", "plot_lateness", "plot_run"]

matplotlib.use("Agg")  # files only; no display on a rig computer or in CI
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil.tools.frequency import MIN_COHERENCE, FrequencyResponse  # noqa: E402
from hil.tools.sim import RunRecord  # noqa: E402
from hil.units import BAR_Pa  # noqa: E402

THETA_LABELS = ("1/m", "b/m", "βA1", "βCi", "βkq", "βA2")


def plot_run(rec: RunRecord, path: str | Path) -> Path:
    """Write a PNG: x and x_d [m], e [mm], u [V], p1 and p2 [bar], and theta_hat/theta_true for ARDSC."""
    with_estimates = rec.controller == "ardsc" and rec.theta_hat and rec.theta_true
    rows = 5 if with_estimates else 4
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.1 * rows), sharex=True, constrained_layout=True)
    t = rec.t_s
    axes[0].plot(t, rec.xd_m, "k--", lw=1.0, label="reference $x_d$")
    axes[0].plot(t, rec.x_m, "C0", lw=1.0, label="position $x$")
    axes[0].set_ylabel("position [m]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].plot(t, [e * 1e3 for e in rec.errors_m], "C3", lw=0.8)
    axes[1].axhline(0.0, color="0.6", lw=0.5)
    axes[1].set_ylabel("error $x - x_d$ [mm]")
    steady = [e * 1e3 for tt, e in zip(t, rec.errors_m) if tt >= 5.0]
    if steady:  # zoom on the steady band; the start-up transient would flatten it
        lo, hi = min(steady), max(steady)
        pad = 0.25 * (hi - lo) + 1e-3
        axes[1].set_ylim(lo - pad, hi + pad)
        axes[1].axvspan(0.0, 5.0, color="0.92", lw=0)
        axes[1].text(0.01, 0.95, "start-up (outside the steady band)", transform=axes[1].transAxes, fontsize=7, va="top")
    axes[2].plot(t, rec.u_V, "C2", lw=0.8)
    axes[2].set_ylabel("command u [V]")
    axes[3].plot(t, [p / BAR_Pa for p in rec.p1_Pa], "C1", lw=0.8, label="$p_1$ (cap)")
    axes[3].plot(t, [p / BAR_Pa for p in rec.p2_Pa], "C4", lw=0.8, label="$p_2$ (rod)")
    axes[3].set_ylabel("pressure [bar]")
    axes[3].legend(loc="upper right", fontsize=8)
    if with_estimates:
        for i, label in enumerate(THETA_LABELS):
            axes[4].plot(t, [th[i] / rec.theta_true[i] for th in rec.theta_hat], lw=0.8, label=label)
        axes[4].set_ylabel(r"$\hat\theta_i / \theta_i$ [-]")
        axes[4].legend(loc="upper right", fontsize=7, ncol=6)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"{rec.controller.upper()}, case {rec.case}, gains '{rec.gains}'")
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_lateness(histogram: Any, bounds: Sequence[Any], path: str | Path, *, title: str) -> Path:
    """Write a PNG of a wake-up lateness :class:`~hil.metrics.DurationHistogram` (1 us bins) on log axes.

    Log-spaced bins from 1 us to the maximum, p50 / p99 / p99.9 and each bound
    (``name``, ``bound_s``: hil.tools.doctor.Bound) as vertical lines.
    """
    counts = np.asarray(histogram.hist, dtype=float)
    lower_us = np.arange(len(counts), dtype=float)
    lower_us[-1] = histogram.max_us  # the overflow bin: everything from its edge on, drawn at the maximum
    top_us = max(histogram.max_us, max(b.bound_s for b in bounds) * 1e6) * 1.5
    edges = np.logspace(0.0, np.log10(top_us), 90)
    binned, _ = np.histogram(np.clip(lower_us, 1.0, top_us), bins=edges, weights=counts)
    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    ax.stairs(binned, edges, fill=True, color="C0", alpha=0.85)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(0.7, max(float(binned.max()), 1.0) * 60)  # headroom above the peak for the legend
    for q, style in (("p50", "-"), ("p99", "--"), ("p99.9", ":")):
        value = histogram.percentile_us(float(q[1:]))
        ax.axvline(max(value, 1.0), color="k", lw=1.0, ls=style, label=f"{q} {value:.0f} µs")
    for i, b in enumerate(bounds):
        ax.axvline(b.bound_s * 1e6, color=f"C{i + 1}", lw=1.5, label=f"{b.name} {b.bound_s * 1e3:g} ms")
    ax.plot([], [], " ", label=f"max {histogram.max_us:.0f} µs, n = {histogram.n}")
    ax.set_xlabel("wake-up lateness after the absolute deadline [µs]")
    ax.set_ylabel("wake-ups (log scale)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.95)
    ax.grid(True, alpha=0.3)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_bode(responses: dict[str, FrequencyResponse], path: str | Path, *, title: str) -> Path:
    """Magnitude and phase of x / x_d over the chirp's sweep, one line per label, the -3 dB line and each
    bandwidth marked; bins of low coherence faded."""
    fig, (mag, ph) = plt.subplots(2, 1, sharex=True, figsize=(8, 6), constrained_layout=True)
    for label, fr in responses.items():
        good = fr.coherence >= MIN_COHERENCE
        line, = mag.semilogx(fr.f_Hz, np.where(good, fr.magnitude_dB, np.nan),
                             label=f"{label}: " + ("bandwidth beyond the sweep" if fr.bandwidth_Hz is None else
                                                   f"-3 dB at {fr.bandwidth_Hz:.2f} Hz, "
                                                   f"{fr.phase_at_bandwidth_deg:.0f} deg"))
        mag.semilogx(fr.f_Hz, fr.magnitude_dB, color=line.get_color(), alpha=0.25)
        ph.semilogx(fr.f_Hz, np.where(good, fr.phase_deg, np.nan), color=line.get_color())
        if fr.bandwidth_Hz is not None:
            mag.axvline(fr.bandwidth_Hz, color=line.get_color(), linestyle=":")
    mag.axhline(-3.0, color="0.5", linestyle="--", linewidth=0.8)
    mag.set_ylabel("|x / x_d| [dB]")
    ph.set_ylabel("phase [deg]")
    ph.set_xlabel("frequency [Hz]")
    # a law that does not follow the sweep (an unwrapped phase running to thousands of degrees) must not squash the
    # others: the view holds a loop's phase range, what lies beyond it runs off the axes
    lo, hi = ph.get_ylim()
    ph.set_ylim(max(lo, -450.0), min(hi, 90.0))
    lo, hi = mag.get_ylim()
    mag.set_ylim(max(lo, -40.0), min(hi, 20.0))
    mag.legend(fontsize=8)
    mag.set_title(title)
    for a in (mag, ph):
        a.grid(True, which="both", alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)

