"""Velocity from an encoder that measures position only: a steady-state Kalman filter.

The paper feeds back measured velocity; a rig's encoder gives position,
quantised to 1 um.  Differencing it at 1 kHz gives +-1 mm/s steps of noise, so the
daemon estimates (x, v) with a Kalman filter whose model is the cylinder's
motion, eq (6) rows 1-2, driven by the *measured* pressure force:

    x' = v,   v' = theta1*(A1 p1 - A2 p2) - theta2*v + w,   w ~ N(0, accel_noise^2)

with theta1, theta2 the controller's initial estimates (1/m, b/m).  The unknown
disturbance and model error go into w.  Discretised exactly for a held force
over one period T; the gain is the steady-state one (Riccati iterated to
convergence at construction), so a step costs a dozen float operations and no
allocation.  Position noise: the quantisation, 1e-6/sqrt(12) m, with margin.

After a gap of k periods (samples lost, a sender or this process not scheduled)
the filter is a Kalman filter again, not a steady one: the covariance is
predicted over the k periods, the gain for that update follows from it, and the
covariance is carried until it is back at the steady state.  With the one-period
gain an innovation built up over k periods was read as one period's worth: the
velocity was corrected about k times too much and the estimate rang (seen on a
loaded machine: predictions off by -0.06, +0.12, -0.62, +1.15 mm after gaps of
20, 2, 10 and 2 periods at 0.37 m/s, an estimator_disagreement fault).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from hil.config import ControllerConfig, EstimatorConfig

__all__ = ["VelocityEstimator"]


class VelocityEstimator:
    """Steady-state Kalman filter on (x, v) with the pressure force as known input."""

    def __init__(self, *, period_s: float, theta1: float, theta2: float,
                 accel_noise_m_s2: float, position_noise_m: float) -> None:
        if min(period_s, theta1, accel_noise_m_s2, position_noise_m) <= 0 or theta2 < 0:
            raise ValueError("period_s, theta1, accel_noise_m_s2, position_noise_m must be positive, theta2 >= 0")
        T = period_s
        decay = math.exp(-theta2 * T)
        # Exact discretisation of x' = v, v' = -theta2 v + theta1 F (F held over T).
        gain_v = (1.0 - decay) / theta2 if theta2 > 0 else T            # int_0^T e^{-theta2 s} ds
        gain_x = (T - gain_v) / theta2 if theta2 > 0 else 0.5 * T * T   # int_0^T int e^{..}
        self._a01, self._a11 = gain_v, decay
        self._bx, self._bv = theta1 * gain_x, theta1 * gain_v
        # Process noise of a white acceleration over one period (discrete white-noise acceleration model).
        q = accel_noise_m_s2 * accel_noise_m_s2
        self._q = (q * T ** 4 / 4.0, q * T ** 3 / 2.0, q * T * T)
        self._r = position_noise_m * position_noise_m
        (self.gain_x, self.gain_v), self._steady_P = self._steady_state()
        #: the covariance (x-x, x-v, v-v in m^2, m^2/s, m^2/s^2) after the last update while it is not the
        #: steady one (after a gap); None at the steady state
        self._P: tuple[float, float, float] | None = None
        self.x_m = self.v_m_s = 0.0
        self._force_N = 0.0
        self._started = False
        #: the last sample minus its prediction over the elapsed periods, in m (0 at the first sample)
        self.innovation_m = 0.0

    @classmethod
    def for_config(cls, controller: ControllerConfig, estimator: EstimatorConfig) -> VelocityEstimator:
        """The daemon's filter: its control period, the initial estimates of theta1 and theta2 (eq (6)),
        the noise of the config's ``estimator`` section."""
        th = controller.adaptation_of().theta_initial
        return cls(period_s=controller.period_s, theta1=th[0], theta2=th[1],
                   accel_noise_m_s2=estimator.accel_noise_m_s2, position_noise_m=estimator.position_noise_m)

    def _predicted_covariance(self, p: tuple[float, float, float], periods: int) -> tuple[float, float, float]:
        """P = A P A' + Q, ``periods`` times, with A = [[1, a01], [0, a11]]."""
        a01, a11 = self._a01, self._a11
        q00, q01, q11 = self._q
        p00, p01, p11 = p
        for _ in range(periods):
            p00, p01, p11 = (p00 + 2 * a01 * p01 + a01 * a01 * p11 + q00, a11 * (p01 + a01 * p11) + q01,
                             a11 * a11 * p11 + q11)
        return p00, p01, p11

    def _gain(self, m: tuple[float, float, float]) -> tuple[float, float]:
        """The Kalman gain of a position sample for the predicted covariance ``m``."""
        s = m[0] + self._r
        return m[0] / s, m[1] / s

    def _posterior(self, m: tuple[float, float, float], k0: float, k1: float) -> tuple[float, float, float]:
        """The covariance after a position sample with gain (k0, k1) on the predicted covariance ``m``."""
        return (1 - k0) * m[0], (1 - k0) * m[1], m[2] - k1 * m[1]

    def _steady_state(self) -> tuple[tuple[float, float], tuple[float, float, float]]:
        """The gain and the posterior covariance that one-period updates converge to (the Riccati recursion
        iterated)."""
        p = (self._r, 0.0, 1.0)
        k0 = k1 = 0.0
        for _ in range(100_000):
            m = self._predicted_covariance(p, 1)
            n0, n1 = self._gain(m)
            p = self._posterior(m, n0, n1)
            if abs(n0 - k0) < 1e-15 and abs(n1 - k1) < 1e-12:
                break
            k0, k1 = n0, n1
        return (n0, n1), p

    def _gap_gain(self, periods: int) -> tuple[float, float]:
        """The gain of an update ``periods`` after the last one, or the first after such an update; the
        covariance is carried on, and dropped once its gain is the steady one again."""
        m = self._predicted_covariance(self._steady_P if self._P is None else self._P, periods)
        k0, k1 = self._gain(m)
        if periods == 1 and abs(k0 - self.gain_x) < 1e-12 and abs(k1 - self.gain_v) < 1e-9:
            self._P = None
            return self.gain_x, self.gain_v
        self._P = self._posterior(m, k0, k1)
        return k0, k1

    def reset(self) -> None:
        """Forget the state: the next sample starts it again (at rest, no innovation)."""
        self._started = False
        self._P = None
        self.innovation_m = 0.0

    def _predicted(self, periods: int) -> tuple[float, float]:
        xp, vp, force = self.x_m, self.v_m_s, self._force_N
        a01, a11, bx, bv = self._a01, self._a11, self._bx, self._bv
        while periods > 0:  # nearly always once: cheaper than building a range
            xp, vp = xp + a01 * vp + bx * force, a11 * vp + bv * force
            periods -= 1
        return xp, vp

    def predicted_m(self, periods: int) -> float:
        """Where the cylinder is predicted ``periods`` after the last sample (force held), m; the state is
        not changed.  Before the first sample: 0."""
        return self._predicted(periods)[0] if self._started else 0.0

    def update(self, x_meas_m: float, force_N: float, periods: int = 1) -> tuple[float, float]:
        """One sample, ``periods`` after the previous one (more than 1: samples were lost on the way):
        the measured position and pressure force of this instant -> (x_hat, v_hat).

        The prediction covers every elapsed period (force held), so a lost sample
        does not show up as a jump in position and velocity; the gain is that of the
        elapsed periods (module docstring), so neither does the correction after it.
        """
        if not self._started:
            self.x_m, self.v_m_s, self._started = x_meas_m, 0.0, True
        else:
            xp, vp = self._predicted(periods)
            innovation = self.innovation_m = x_meas_m - xp
            if periods == 1 and self._P is None:
                gain_x, gain_v = self.gain_x, self.gain_v
            else:
                gain_x, gain_v = self._gap_gain(periods)
            self.x_m = xp + gain_x * innovation
            self.v_m_s = vp + gain_v * innovation
        self._force_N = force_N
        return self.x_m, self.v_m_s
