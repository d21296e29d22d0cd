"""The closed loop's frequency response x / x_d from a chirp run, estimated as signal processing does it.

H1 estimator with Welch averaging (scipy.signal): ``H(f) = P_xd,x(f) / P_xd,xd(f)``, the cross spectral density
of reference and position over the reference's own, each averaged over Hann-windowed segments with half
overlap; the coherence says where the estimate holds (the sweep put energy there and the loop answered
linearly).  The -3 dB bandwidth of the tracking loop is the lowest frequency inside the sweep, where the
coherence is at least ``MIN_COHERENCE``, at which the magnitude falls below 1/sqrt(2), -3 dB of the ideal
x = x_d (interpolated between bins), with the phase there; None when it stays above over the whole sweep.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import signal

__all__ = ["MIN_COHERENCE", "FrequencyResponse", "frequency_response"]

#: bins below this coherence are left out of the bandwidth and drawn faded
MIN_COHERENCE = 0.9


@dataclass(frozen=True)
class FrequencyResponse:
    """H(f) of x over x_d inside the sweep: frequencies in Hz, magnitude in dB, phase in degrees, coherence."""

    f_Hz: np.ndarray
    magnitude_dB: np.ndarray
    phase_deg: np.ndarray
    coherence: np.ndarray
    bandwidth_Hz: float | None     # None: the magnitude stays above -3 dB over the whole sweep
    phase_at_bandwidth_deg: float | None

    def summary(self) -> dict[str, float | None]:
        return {"bandwidth_Hz": self.bandwidth_Hz, "phase_at_bandwidth_deg": self.phase_at_bandwidth_deg,
                "f_min_Hz": float(self.f_Hz[0]) if len(self.f_Hz) else None,
                "f_max_Hz": float(self.f_Hz[-1]) if len(self.f_Hz) else None}


def frequency_response(t_s: Sequence[float], xd_m: Sequence[float], x_m: Sequence[float], *, f_lo_Hz: float,
                       f_hi_Hz: float, resolution_Hz: float | None = None) -> FrequencyResponse:
    """H(f) = x / x_d between ``f_lo_Hz`` and ``f_hi_Hz`` from samples at a constant step (see the module doc);
    ``resolution_Hz``: the bin width (default: a quarter of ``f_lo_Hz``, so that the sweep's start is resolved)."""
    t = np.asarray(t_s, dtype=float)
    fs = 1.0 / float(np.median(np.diff(t)))
    u = np.asarray(xd_m, dtype=float) - float(np.mean(xd_m))
    y = np.asarray(x_m, dtype=float) - float(np.mean(x_m))
    nperseg = min(len(t), int(2 ** math.ceil(math.log2(fs / (resolution_Hz or f_lo_Hz / 4.0)))))
    f, p_uy = signal.csd(u, y, fs=fs, nperseg=nperseg)
    _, p_uu = signal.welch(u, fs=fs, nperseg=nperseg)
    _, coh = signal.coherence(u, y, fs=fs, nperseg=nperseg)
    keep = (f >= f_lo_Hz) & (f <= f_hi_Hz) & (p_uu > 0)
    f, h, coh = f[keep], p_uy[keep] / p_uu[keep], coh[keep]
    mag = 20.0 * np.log10(np.abs(h))
    phase = np.degrees(np.unwrap(np.angle(h)))
    return FrequencyResponse(f, mag, phase, coh, *_bandwidth(f, mag, phase, coh))


def _bandwidth(f: np.ndarray, mag: np.ndarray, phase: np.ndarray,
               coh: np.ndarray) -> tuple[float | None, float | None]:
    good = np.flatnonzero(coh >= MIN_COHERENCE)
    if not len(good):
        return None, None
    for a, b in zip(good, good[1:]):
        if mag[b] < -3.0 <= mag[a]:
            w = (-3.0 - mag[a]) / (mag[b] - mag[a])
            at = phase[a] + w * (phase[b] - phase[a])
            return float(f[a] + w * (f[b] - f[a])), float((at + 180.0) % 360.0 - 180.0)  # in [-180, 180)
    return None, None
