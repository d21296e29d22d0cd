"""What the commands print: the results table, one JSON object, a progress line."""
from __future__ import annotations

import argparse
import math
import sys
from hil import jsonout
from collections.abc import Callable
from typing import Any, TextIO

__all__ = ["print_json", "Progress", "results_table"]


def print_json(obj: Any, stream: TextIO | None = None) -> None:
    """Exactly one JSON object on one line, so `| jq` and `json.loads` both work."""
    stream = stream or sys.stdout
    stream.write(jsonout.dumps(obj) + "\n")
    stream.flush()


def results_table(summary: dict[str, Any]) -> str:
    """The table of `hil sim` and `hil demo`: error bands in mm, peak command, final estimates."""
    lines = [
        f"controller {summary['controller']}  case {summary['case']}  gains {summary['gains']}  "
        f"duration {summary['duration_s']:g} s"
        + (f"  command delay {summary['delay_s'] * 1e3:g} ms" if summary.get("delay_s") else ""),
        f"{'window':<20}{'e_min [mm]':>12}{'e_max [mm]':>12}{'e_rms [mm]':>12}",
    ]
    for key, label in (("steady", "steady (t >= 5 s)"), ("total", "total")):
        band = summary[key]
        lines.append(f"{label:<20}" + "".join(f"{_figure(band[k], '.4f'):>12}" for k in ("e_min_mm", "e_max_mm",
                                                                                      "e_rms_mm")))
    lines.append(f"peak |u|: {_figure(summary['u_max_V'], '.3f')} V (steady window: "
                 f"{_figure(summary['u_max_steady_V'], '.3f')} V)")
    if summary.get("theta_hat_final"):
        lines.append("theta_hat final: " + ", ".join(f"{v:.6g}" for v in summary["theta_hat_final"]))
    if summary.get("steps"):  # a step series: the step-response figures (hil.metrics.step_response)
        lines.append(f"{'step':<24}{'rise [s]':>10}{'overshoot [%]':>15}{'settling 2 % [s]':>18}{'steady [mm]':>13}")
        for st in summary["steps"]:
            lines.append(f"{st['from_mm']:+.1f} -> {st['to_mm']:+.1f} mm at {st['t_s']:g} s".ljust(24)
                         + f"{_figure(st['rise_s'], '.3f'):>10}{_figure(st['overshoot_pct'], '.2f'):>15}"
                         + f"{_figure(st['settling_s'], '.3f'):>18}{_figure(st['steady_error_mm'], '+.4f'):>13}")
    return "\n".join(lines)


def _figure(value: float | None, spec: str) -> str:
    """A figure for a person: ``-`` where it does not exist (nan inside, null in a JSON summary)."""
    return "-" if value is None or value != value else format(value, spec)


class Progress:
    """A one-line progress bar on stderr, drawn only when stderr is a terminal: a fraction done, or (:meth:`count`)
    a count done in a time, with the rate and the time left at that rate."""

    def __init__(self, label: str, stream: TextIO | None = None, *, unit: str = "") -> None:
        self.label = label
        self.unit = f" {unit}" if unit else ""
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty()

    def __call__(self, fraction: float) -> None:
        self._draw(fraction, "")

    def count(self, done: int, total: int, elapsed_s: float) -> None:
        """``done`` of ``total`` after ``elapsed_s``: the bar, the rate per second, the time left at that rate."""
        rate = done / elapsed_s if elapsed_s > 0 else 0.0
        left = f"{_clock((total - done) / rate)} left" if rate > 0 else "time left unknown"
        self._draw(done / total if total else 1.0, f"  {done}/{total}{self.unit}, {rate:.1f}{self.unit}/s, {left}")

    def _draw(self, fraction: float, tail: str) -> None:
        if not self.enabled:
            return
        filled = int(fraction * 30)
        # \x1b[K clears what a longer line drawn before left on the right
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (30 - filled)}] {fraction * 100:5.1f}%{tail}\x1b[K")
        if fraction >= 1.0:
            self.stream.write("\n")
        self.stream.flush()


def _clock(seconds: float) -> str:
    """A duration as a person reads it on a clock: 0:07, 12:30, 2:05:00."""
    minutes, s = divmod(int(math.ceil(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{s:02d}" if hours else f"{minutes}:{s:02d}"


def positive(kind: type = float) -> Callable[[str], Any]:
    """An argparse type: a finite number above 0 (``--duration nan``, ``inf`` and ``-5`` refused by name)."""
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {'number' if kind is float else 'whole number'} > 0, "
                                             f"got {text!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
        return value
    return parse


def non_negative(text: str) -> float:
    """An argparse type: a finite number >= 0 (a delay, a tolerance, a wait)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value
