"""A recorded trace as one picture: the paper's Fig. 4 panels, the lifecycle, and the loop's timing.

Left column, on the control time base (encoder samples since activation x
period, as `hil sim --plot`; negative before activation): position x from
the recorded encoder frames and the reference x_d of the replayed core [m];
tracking error x - x_d [mm]; valve command from the recorded command frames
(and the replayed core's where they differ) [V]; pressures p1, p2 from the
recorded pressure frames [bar]; the lifecycle state from the recorded
status frames.  Right column, on the recording's clock: loop period
(inter-arrival of received encoder frames) [ms] and frame-to-command
latency (received encoder frame to the sent command echoing its alive
counter; only where the signal map has counter and echo) [us], when the
trace has both directions.  Which frames and signals those are, and their
units, comes from the config's signal map (:mod:`hil.codec.signals`); the names
above are those of ``dbc/vccs.dbc``.

The series are gathered while the trace replays (:mod:`hil.trace.report_data`):
each line is its signal's lowest and highest value per span of the time axis
(:mod:`hil.trace.envelope`, at most 4096 spans), the histograms are 0.1 us bins,
so a trace of hours draws in the memory of one of seconds.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

__all__ = ["STATE_NAMES", "plot_report", "report_summary"]

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.gridspec import GridSpec  # noqa: E402

from hil.daemon.lifecycle import State  # noqa: E402
from hil.metrics import DurationHistogram  # noqa: E402
from hil.trace.replay import ReplayRun  # noqa: E402

STATE_NAMES = [s.name.lower() for s in State]


def _stats(h: DurationHistogram, scale: float) -> dict[str, float | int | None]:
    """n, p50, p99, max and mean of a histogram in us, times ``scale`` (1e-3: ms); None without durations."""
    if h.n == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None}
    return {"n": h.n, "p50": round(h.percentile_us(50) * scale, 7), "p99": round(h.percentile_us(99) * scale, 7),
            "max": h.max_us * scale, "mean": h.sum_us / h.n * scale}


def report_summary(data: dict[str, Any], replay: dict[str, Any]) -> dict[str, Any]:
    """The JSON of `hil report --json`: replay verdict, metrics and timing figures."""
    keys = ("trace", "format", "view", "settings", "frames", "frame_kinds", "commands_compared", "mismatches",
            "first_mismatch", "rejected", "steady", "total", "u_max_V", "final_state", "faults", "read_problems")
    out = {k: replay[k] for k in keys}
    out["lifecycle"] = [STATE_NAMES[s] if 0 <= s < len(STATE_NAMES) else str(s) for s in data["lifecycle"]]
    out["loop_period_ms"] = _stats(data["loop_ms"], 1e-3)
    out["latency_us"] = _stats(data["latency_us"], 1.0)
    return out


def _fmt(value: float, unit: str) -> str:
    return f"{value:.0f} {unit}" if abs(value) >= 100 else f"{value:.3g} {unit}"


def _hist(ax: Any, h: DurationHistogram, scale: float, unit: str, label: str, title: str, colour: str,
          empty: str) -> None:
    """The histogram ``h`` (us, times ``scale`` on the axis) in 60 bins up to its p99.9, log counts."""
    ax.set_title(title, fontsize=10)
    if h.n == 0:
        ax.text(0.5, 0.5, empty, transform=ax.transAxes, ha="center", va="center", fontsize=9, color="0.4", wrap=True)
        ax.set_xticks([])
        ax.set_yticks([])
        return
    edges_us, weights = h.filled_bins()
    values = np.asarray(edges_us) * scale
    hi = h.percentile_us(99.9) * scale
    lo = float(values.min())
    span = max(hi - lo, 1e-9)
    bins = np.linspace(lo - 0.02 * span, hi + 0.02 * span, 60)
    counts, _ = np.histogram(np.clip(values, bins[0], bins[-1]), bins=bins, weights=weights)
    ax.stairs(counts, bins, fill=True, color=colour, alpha=0.85)
    ax.set_yscale("log")
    ax.set_ylim(0.7, max(float(np.max(counts)), 1.0) * 60)  # headroom above the peak for the legend
    ax.set_xlabel(f"{label} [{unit}]")
    ax.set_ylabel("frames (log scale)")
    p50, p99, vmax = h.percentile_us(50) * scale, h.percentile_us(99) * scale, h.max_us * scale
    ax.axvline(p50, color="k", lw=1.0, ls="-", label=f"p50 {_fmt(p50, unit)}")
    ax.axvline(p99, color="k", lw=1.0, ls="--", label=f"p99 {_fmt(p99, unit)}")
    ax.plot([], [], " ", label=f"max {_fmt(vmax, unit)}" + (" (beyond p99.9: last bin)" if vmax > bins[-1] else ""))
    ax.plot([], [], " ", label=f"n = {h.n}")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.95)
    ax.grid(True, alpha=0.3)


def plot_report(run: ReplayRun, replay: dict[str, Any], path: str | Path, data: dict[str, Any]) -> Path:
    """Write the PNG of ``data`` (:meth:`hil.trace.report_data.ReportSeries.finish`); returns its path."""
    smap = run.core.signals   # frame names in the labels, as the rig's DBC has them
    enc, cmd, status = smap.encoder_message, smap.command_message, smap.status_message
    fig = plt.figure(figsize=(15, 11.5), constrained_layout=True)
    gs = GridSpec(6, 2, figure=fig, width_ratios=[2.3, 1], height_ratios=[1.25, 1, 1, 1, 0.6, 0.05])
    left = [fig.add_subplot(gs[0, 0])]
    for r in range(1, 5):
        left.append(fig.add_subplot(gs[r, 0], sharex=left[0]))
    t_x = data["x"][0]
    t_first = float(np.nanmin(t_x)) if np.isfinite(t_x).any() else 0.0
    pre = data["activated"] and t_first < 0

    ax = left[0]
    ax.plot(*data["x"], "C0", lw=2.2, alpha=0.8, label=f"position $x$ (recorded {enc})")
    ax.plot(*data["xd"], "k--", lw=1.0, label="reference $x_d$ (replayed core)")
    ax.set_ylabel("position [m]")
    ax.legend(loc="best", fontsize=8)

    ax = left[1]
    t_e, err_mm = data["err_mm"]
    ax.plot(t_e, err_mm, "C3", lw=0.9)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_ylabel("error $x - x_d$ [mm]")
    if len(err_mm):
        lo, hi = float(np.min(err_mm)), float(np.max(err_mm))
        pad = 0.15 * (hi - lo) + 1e-3
        ax.set_ylim(lo - pad, hi + pad)

    ax = left[2]
    ax.plot(*data["u"], "C2", lw=1.0, label=f"recorded {cmd}")
    mismatched = replay.get("mismatches", 0) > 0
    if mismatched and len(data["u_comp"][1]):
        ax.plot(*data["u_comp"], color="C1", lw=0.9, ls="--", label="replayed core (where it differs)")
    ax.set_ylabel("command $u$ [V]")
    ax.axhline(0.0, color="0.5", lw=0.6)
    first = replay.get("first_mismatch") or {}
    if first.get("t_control_s") is not None:
        ax.axvline(first["t_control_s"], color="C3", lw=1.0, ls=":",
                   label=f"first divergence (command {first['command_index']})")
    if mismatched and len(data["u_diff_mV"][1]):
        twin = ax.twinx()
        twin.plot(*data["u_diff_mV"], color="C3", lw=0.7, alpha=0.8, label="replayed - recorded (right axis)")
        twin.set_ylabel("replayed - recorded [mV]", color="C3")
        twin.tick_params(axis="y", colors="C3")
        handles = ax.get_legend_handles_labels()
        extra = twin.get_legend_handles_labels()
        twin.legend(handles[0] + extra[0], handles[1] + extra[1], loc="lower left", fontsize=8, framealpha=0.95)

    ax = left[3]
    ax.plot(*data["p1"], "C1", lw=1.0, label="$p_1$ (cap side)")
    ax.plot(*data["p2"], "C4", lw=1.0, label="$p_2$ (rod side)")
    ax.set_ylabel("pressure [bar]")
    ax.legend(loc="best", fontsize=8)

    ax = left[4]
    if len(data["s_state"][1]):
        ax.step(*data["s_state"], where="post", color="k", lw=1.2, label=f"recorded {status}")
        source = f"recorded {status}"
    else:
        ax.step(*data["states"], where="post", color="k", lw=1.2)
        source = "replayed core"
    ax.set_yticks(range(len(STATE_NAMES)), STATE_NAMES, fontsize=8)
    ax.set_ylim(-0.5, len(STATE_NAMES) - 0.5)
    ax.set_ylabel("lifecycle")
    ax.text(0.005, 0.92, source, transform=ax.transAxes, fontsize=7, va="top", color="0.35")
    ax.set_xlabel("control time [s]  (encoder samples since activation x period; < 0: before activation)"
                  if data["activated"] else "time since the first encoder sample [s]")
    for a in left:
        a.grid(True, alpha=0.3)
        if pre:
            a.axvspan(t_first, 0.0, color="0.9", lw=0, zorder=0)
    for a in left[:-1]:
        plt.setp(a.get_xticklabels(), visible=False)
    if pre:
        left[0].text(0.0, 1.01, " activation", transform=left[0].get_xaxis_transform(), fontsize=7, color="0.35")

    lockstep = run.settings.cfg.lockstep
    h1 = fig.add_subplot(gs[0:2, 1])
    _hist(h1, data["loop_ms"], 1e-3, "ms", "encoder frame inter-arrival",
          f"loop period: received {enc} frames" + ("\n(lock-step: paced by the round trip, not 1 ms)"
                                                             if lockstep else ""),
          "C0", "fewer than two encoder frames")
    h2 = fig.add_subplot(gs[2:4, 1])
    _hist(h2, data["latency_us"], 1.0, "µs", f"received {enc} -> sent {cmd}",
          f"frame-to-command latency\n({cmd} echoing the encoder's alive counter)", "C2",
          data["latency_unmeasurable"] or f"needs both directions in the trace:\nreceived {enc} and sent {cmd}")
    box = fig.add_subplot(gs[4:6, 1])
    box.axis("off")
    box.text(0.0, 1.0, _summary_text(replay), transform=box.transAxes, va="top", ha="left", fontsize=8,
             family="monospace")
    s = replay["settings"]
    verdict = ("replay bit-exact" if replay["tolerance_V"] == 0 else "replay within tolerance") \
        if not replay["mismatches"] and replay["commands_compared"] else \
        f"replay: {replay['mismatches']} mismatches of {replay['commands_compared']}"
    fig.suptitle(f"{Path(replay['trace']).name}: {s['controller'].upper()}, gains '{s['gains']}', "
                 f"{'lock-step' if s['lockstep'] else 'real time'} - {verdict}", fontsize=12)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _summary_text(r: dict[str, Any]) -> str:
    f = {k: v for k, v in r["frames"].items() if v}
    lines = ["frames: " + ", ".join(f"{k} {v}" for k, v in f.items())]
    if len(lines[0]) > 60:
        items = [f"{k} {v}" for k, v in f.items()]
        lines = ["frames:"] + ["  " + ", ".join(items[i:i + 2]) for i in range(0, len(items), 2)]
    rejected = ", ".join(f"{k} {v}" for k, v in r["rejected"].items()) or "none"
    lines.append(f"rejected: {rejected}")
    lines.append(f"commands compared {r['commands_compared']}, mismatches {r['mismatches']}")
    m = r.get("first_mismatch")
    if m:
        lines.append(f"first divergence: command {m['command_index']}"
                     + (f" at {m['position']}" if m.get("position") else ""))
    for key, label in (("steady", "steady (t >= 5 s)"), ("total", "total")):
        b = r[key]
        if any(math.isnan(b[k]) for k in ("e_min_mm", "e_max_mm", "e_rms_mm")):
            lines.append(f"{label}: no samples")
            continue
        lines.append(f"{label}: e [mm] min {b['e_min_mm']:+.4f}  max {b['e_max_mm']:+.4f}  rms {b['e_rms_mm']:.4f}")
    lines.append(f"final state {r['final_state']}, faults {len(r['faults'])}")
    if r["read_problems"]:
        lines.append(f"file problems: {len(r['read_problems'])} (first: {r['read_problems'][0]['position']})")
    return "\n".join(lines)
