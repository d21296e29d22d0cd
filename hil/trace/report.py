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
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

__all__ = ["STATE_NAMES", "plot_report", "report_summary", "series"]

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.gridspec import GridSpec  # noqa: E402

from hil.metrics import percentile  # noqa: E402
from hil.daemon.lifecycle import State  # noqa: E402
from hil.codec.signals import SignalRef  # noqa: E402
from hil.trace.replay import ReplayRun  # noqa: E402
from hil.units import BAR_Pa  # noqa: E402

STATE_NAMES = [s.name.lower() for s in State]


def _si(sig: dict[str, float] | None, ref: SignalRef | None, default: float) -> float:
    """The quantity ``ref`` in SI from a decoded frame; ``default`` without the frame, the entry or the signal."""
    if sig is None or ref is None or ref.signal not in sig:
        return default
    return ref.to_si(sig[ref.signal])


def _decoder(run: ReplayRun, name: str):
    message = run.core.codec.message(name)

    def decode(data: bytes) -> dict[str, float] | None:
        try:
            return message.decode(bytes(data), decode_choices=False)
        except Exception:  # noqa: BLE001 - a damaged frame is simply not drawn
            return None
    return decode


def series(run: ReplayRun) -> dict[str, Any]:
    """The arrays the picture and the JSON are made of."""
    trace, core = run.trace, run.core
    frames, received = trace.frames, run.received
    codec, smap = core.codec, core.signals
    sensors, command, status = smap.sensors, smap.command, smap.status
    period = core.period_s
    names = (smap.encoder_message, *smap.pressure_messages, smap.command_message, smap.status_message)
    kinds = {codec.key(n): n for n in names if n is not None}

    def kind(i: int) -> str | None:
        m = frames[i]
        if m.is_error_frame or m.is_remote_frame or m.is_fd:
            return None
        return kinds.get((m.arbitration_id, bool(m.is_extended_id)))

    # encoder samples the core accepted: control time base
    idx = np.array([s[0] for s in run.samples], dtype=int)
    act = np.array([s[1] for s in run.samples], dtype=int)
    states = np.array([s[2] for s in run.samples], dtype=int)
    t = np.full(len(idx), np.nan)
    active = np.flatnonzero(act >= 0)
    if len(active):
        t[active] = np.asarray(core.t_s)[act[active]]
        j0, j1 = active[0], active[-1]
        t[:j0] = t[j0] - (j0 - np.arange(j0)) * period
        t[j1 + 1:] = t[j1] + (np.arange(j1 + 1, len(t)) - j1) * period
        activated = True
    else:
        t = np.arange(len(idx)) * period
        activated = False
    dec_enc = _decoder(run, smap.encoder_message)
    x, counters, enc_ts = [], [], []
    for i in idx:
        sig = dec_enc(frames[i].data)
        x.append(_si(sig, sensors.position_m, math.nan))
        counters.append(int(_si(sig, sensors.encoder_counter, -1)))  # -1: no counter (no latency figure)
        enc_ts.append(frames[i].timestamp)
    enc_ts_arr = np.asarray(enc_ts, dtype=float)
    order = np.argsort(enc_ts_arr, kind="stable")

    def to_control_time(ts: list[float]) -> np.ndarray:
        if len(idx) < 2:
            return np.full(len(ts), np.nan)
        return np.interp(np.asarray(ts, dtype=float), enc_ts_arr[order], t[order])

    xd = np.full(len(idx), np.nan)
    xd[active] = np.asarray(core.xd_m)[act[active]] if len(active) else []
    # recorded frames by kind and direction
    chambers = {"p1": sensors.p1_Pa, "p2": sensors.p2_Pa}
    p_ts: dict[str, list[float]] = {c: [] for c in chambers}
    p: dict[str, list[float]] = {c: [] for c in chambers}
    c_ts, u_rec, echo = [], [], []
    s_ts, s_state, s_fault = [], [], []
    decoders = {n: _decoder(run, n) for n in kinds.values()}
    dec_c = decoders[smap.command_message]

    def command_V(sig: dict[str, float]) -> float:
        return _si(sig, command.valve_V, math.nan) if _si(sig, command.enable, 1.0) else 0.0

    for i, msg in enumerate(frames):
        k = kind(i)
        if k is None:
            continue
        if received[i] and k in smap.pressure_messages:
            sig = decoders[k](msg.data)
            for c, ref in chambers.items():
                if sig and ref.message == k:
                    p_ts[c].append(msg.timestamp)
                    p[c].append(_si(sig, ref, math.nan) / BAR_Pa)  # bar on the plot
        elif k == smap.command_message and not received[i]:
            sig = dec_c(msg.data)
            if sig:
                c_ts.append(msg.timestamp)
                u_rec.append(command_V(sig))
                echo.append(int(_si(sig, command.encoder_counter_echo, -2)))  # -2: no echo, matches nothing
        elif k == smap.status_message and not received[i]:
            sig = decoders[k](msg.data)
            if sig:
                s_ts.append(msg.timestamp)
                s_state.append(int(_si(sig, status.lifecycle_state, -1)))
                s_fault.append(int(_si(sig, status.fault_code, 0)))
    # computed commands on the same axis (by the encoder sample that triggered them)
    u_comp_t, u_comp = [], []
    pos_of = {int(i): j for j, i in enumerate(idx)}
    for c in run.computed:
        if c.trigger_index is None or c.trigger_index not in pos_of:
            continue
        sig = dec_c(c.data)
        if sig:
            u_comp_t.append(t[pos_of[c.trigger_index]])
            u_comp.append(command_V(sig))
    # replayed minus recorded, command by command (small divergences vanish in the V scale)
    diff = []
    for k, c in enumerate(run.computed[:len(u_rec)]):
        sig = dec_c(c.data)
        diff.append(command_V(sig) - u_rec[k] if sig else math.nan)
    u_t_all = to_control_time(c_ts)
    # timing on the recording's clock
    enc_rx_ts = [frames[i].timestamp for i in idx]
    loop_ms = np.diff(np.asarray(enc_rx_ts, dtype=float)) * 1e3 if len(enc_rx_ts) > 1 else np.array([])
    modulus = smap.counter_modulus(codec) or 1
    latency_us = _latencies_us(enc_rx_ts, counters, c_ts, echo, modulus=modulus, period_s=period)
    return {
        "t": t, "x": np.asarray(x), "xd": xd, "states": states, "activated": activated,
        "p1_t": to_control_time(p_ts["p1"]), "p1": np.asarray(p["p1"]),
        "p2_t": to_control_time(p_ts["p2"]), "p2": np.asarray(p["p2"]),
        "u_t": u_t_all, "u": np.asarray(u_rec), "u_diff": np.asarray(diff) * 1e3,
        "u_comp_t": np.asarray(u_comp_t), "u_comp": np.asarray(u_comp),
        "s_t": to_control_time(s_ts), "s_state": np.asarray(s_state, dtype=int), "s_fault": np.asarray(s_fault),
        "loop_ms": loop_ms, "latency_us": latency_us,
    }


def _latencies_us(enc_ts: list[float], counters: list[int], cmd_ts: list[float], echo: list[int], *,
                  modulus: int, period_s: float) -> np.ndarray:
    """Per sent command: time since the newest received encoder frame with the counter it echoes (once each)."""
    if not enc_ts or not cmd_ts:
        return np.array([])
    events = sorted([(ts, 0, c) for ts, c in zip(enc_ts, counters)] + [(ts, 1, e) for ts, e in zip(cmd_ts, echo)])
    last: dict[int, float] = {}
    out = []
    horizon = modulus * period_s * 4  # older than this: not the frame it echoes
    for ts, is_cmd, counter in events:
        if not is_cmd:
            last[counter] = ts
        elif counter in last:
            dt = ts - last.pop(counter)
            if 0.0 <= dt <= horizon:
                out.append(dt * 1e6)
    return np.asarray(out)


def _stats(values: np.ndarray) -> dict[str, float | int | None]:
    if len(values) == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None, "mean": None}
    v = [float(x) for x in values]
    return {"n": len(v), "p50": percentile(v, 50), "p99": percentile(v, 99), "max": max(v),
            "mean": float(np.mean(values))}


def report_summary(run: ReplayRun, data: dict[str, Any], replay: dict[str, Any]) -> dict[str, Any]:
    """The JSON of `hil report --json`: replay verdict, metrics and timing figures."""
    keys = ("trace", "format", "view", "settings", "frames", "frame_kinds", "commands_compared", "mismatches",
            "first_mismatch", "rejected", "steady", "total", "u_max_V", "final_state", "faults", "read_problems")
    out = {k: replay[k] for k in keys}
    states = [STATE_NAMES[s] if 0 <= s < len(STATE_NAMES) else str(s) for s in data["s_state"]]
    out["lifecycle"] = list(dict.fromkeys(states))
    out["loop_period_ms"] = _stats(data["loop_ms"])
    out["latency_us"] = _stats(data["latency_us"])
    return out


def _fmt(value: float, unit: str) -> str:
    return f"{value:.0f} {unit}" if abs(value) >= 100 else f"{value:.3g} {unit}"


def _hist(ax: Any, values: np.ndarray, unit: str, label: str, title: str, colour: str, empty: str) -> None:
    ax.set_title(title, fontsize=10)
    if len(values) == 0:
        ax.text(0.5, 0.5, empty, transform=ax.transAxes, ha="center", va="center", fontsize=9, color="0.4", wrap=True)
        ax.set_xticks([])
        ax.set_yticks([])
        return
    hi = float(np.percentile(values, 99.9))
    lo = float(np.min(values))
    span = max(hi - lo, 1e-9)
    bins = np.linspace(lo - 0.02 * span, hi + 0.02 * span, 60)
    counts, _, _ = ax.hist(np.clip(values, bins[0], bins[-1]), bins=bins, color=colour, alpha=0.85)
    ax.set_yscale("log")
    ax.set_ylim(0.7, max(float(np.max(counts)), 1.0) * 60)  # headroom above the peak for the legend
    ax.set_xlabel(f"{label} [{unit}]")
    ax.set_ylabel("frames (log scale)")
    p50, p99, vmax = (float(np.percentile(values, q)) for q in (50, 99, 100))
    ax.axvline(p50, color="k", lw=1.0, ls="-", label=f"p50 {_fmt(p50, unit)}")
    ax.axvline(p99, color="k", lw=1.0, ls="--", label=f"p99 {_fmt(p99, unit)}")
    ax.plot([], [], " ", label=f"max {_fmt(vmax, unit)}" + (" (beyond p99.9: last bin)" if vmax > bins[-1] else ""))
    ax.plot([], [], " ", label=f"n = {len(values)}")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.95)
    ax.grid(True, alpha=0.3)


def plot_report(run: ReplayRun, replay: dict[str, Any], path: str | Path,
                data: dict[str, Any] | None = None) -> Path:
    """Write the PNG; returns its path."""
    data = data or series(run)
    smap = run.core.signals   # frame names in the labels, as the rig's DBC has them
    enc, cmd, status = smap.encoder_message, smap.command_message, smap.status_message
    fig = plt.figure(figsize=(15, 11.5), constrained_layout=True)
    gs = GridSpec(6, 2, figure=fig, width_ratios=[2.3, 1], height_ratios=[1.25, 1, 1, 1, 0.6, 0.05])
    left = [fig.add_subplot(gs[0, 0])]
    for r in range(1, 5):
        left.append(fig.add_subplot(gs[r, 0], sharex=left[0]))
    t, x, xd = data["t"], data["x"], data["xd"]
    pre = t < 0 if data["activated"] else np.zeros(len(t), dtype=bool)

    ax = left[0]
    ax.plot(t, x, "C0", lw=2.2, alpha=0.8, label=f"position $x$ (recorded {enc})")
    ax.plot(t, xd, "k--", lw=1.0, label="reference $x_d$ (replayed core)")
    ax.set_ylabel("position [m]")
    ax.legend(loc="best", fontsize=8)

    ax = left[1]
    err_mm = (x - xd) * 1e3
    ax.plot(t, err_mm, "C3", lw=0.9)
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_ylabel("error $x - x_d$ [mm]")
    good = np.isfinite(err_mm)
    if good.any():
        lo, hi = float(np.min(err_mm[good])), float(np.max(err_mm[good]))
        pad = 0.15 * (hi - lo) + 1e-3
        ax.set_ylim(lo - pad, hi + pad)

    ax = left[2]
    ax.plot(data["u_t"], data["u"], "C2", lw=1.0, label=f"recorded {cmd}")
    mismatched = replay.get("mismatches", 0) > 0
    if mismatched and len(data["u_comp"]):
        ax.plot(data["u_comp_t"], data["u_comp"], color="C1", lw=0.9, ls="--", label="replayed core")
    ax.set_ylabel("command $u$ [V]")
    ax.axhline(0.0, color="0.5", lw=0.6)
    first = replay.get("first_mismatch") or {}
    if first.get("t_control_s") is not None:
        ax.axvline(first["t_control_s"], color="C3", lw=1.0, ls=":",
                   label=f"first divergence (command {first['command_index']})")
    if mismatched and len(data["u_diff"]):
        twin = ax.twinx()
        twin.plot(data["u_t"][:len(data["u_diff"])], data["u_diff"], color="C3", lw=0.7, alpha=0.8,
                  label="replayed - recorded (right axis)")
        twin.set_ylabel("replayed - recorded [mV]", color="C3")
        twin.tick_params(axis="y", colors="C3")
        handles = ax.get_legend_handles_labels()
        extra = twin.get_legend_handles_labels()
        twin.legend(handles[0] + extra[0], handles[1] + extra[1], loc="lower left", fontsize=8, framealpha=0.95)

    ax = left[3]
    ax.plot(data["p1_t"], data["p1"], "C1", lw=1.0, label="$p_1$ (cap side)")
    ax.plot(data["p2_t"], data["p2"], "C4", lw=1.0, label="$p_2$ (rod side)")
    ax.set_ylabel("pressure [bar]")
    ax.legend(loc="best", fontsize=8)

    ax = left[4]
    if len(data["s_state"]):
        ax.step(data["s_t"], data["s_state"], where="post", color="k", lw=1.2, label=f"recorded {status}")
        source = f"recorded {status}"
    else:
        ax.step(t, data["states"], where="post", color="k", lw=1.2)
        source = "replayed core"
    ax.set_yticks(range(len(STATE_NAMES)), STATE_NAMES, fontsize=8)
    ax.set_ylim(-0.5, len(STATE_NAMES) - 0.5)
    ax.set_ylabel("lifecycle")
    ax.text(0.005, 0.92, source, transform=ax.transAxes, fontsize=7, va="top", color="0.35")
    ax.set_xlabel("control time [s]  (encoder samples since activation x period; < 0: before activation)"
                  if data["activated"] else "time since the first encoder sample [s]")
    for a in left:
        a.grid(True, alpha=0.3)
        if pre.any():
            a.axvspan(float(np.nanmin(t)), 0.0, color="0.9", lw=0, zorder=0)
    for a in left[:-1]:
        plt.setp(a.get_xticklabels(), visible=False)
    if pre.any():
        left[0].text(0.0, 1.01, " activation", transform=left[0].get_xaxis_transform(), fontsize=7, color="0.35")

    lockstep = run.settings.cfg.lockstep
    h1 = fig.add_subplot(gs[0:2, 1])
    _hist(h1, data["loop_ms"], "ms", "encoder frame inter-arrival",
          f"loop period: received {enc} frames" + ("\n(lock-step: paced by the round trip, not 1 ms)"
                                                             if lockstep else ""),
          "C0", "fewer than two encoder frames")
    h2 = fig.add_subplot(gs[2:4, 1])
    _hist(h2, data["latency_us"], "µs", f"received {enc} -> sent {cmd}",
          f"frame-to-command latency\n({cmd} echoing the encoder's alive counter)", "C2",
          f"needs both directions in the trace:\nreceived {enc} and sent {cmd}")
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
