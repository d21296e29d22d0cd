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
"""
from __future__ import annotations

import math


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
        self.gain_x, self.gain_v = self._steady_gain(T, accel_noise_m_s2, position_noise_m)
        self.x_m = self.v_m_s = 0.0
        self._force_N = 0.0
        self._started = False
        #: the last sample minus its one-period prediction, in m (0 at the first sample)
        self.innovation_m = 0.0

    def _steady_gain(self, T: float, sigma_a: float, sigma_x: float) -> tuple[float, float]:
        a01, a11 = self._a01, self._a11
        # Process noise of a white acceleration over one period (discrete white-noise acceleration model).
        q = sigma_a * sigma_a
        q00, q01, q11 = q * T ** 4 / 4.0, q * T ** 3 / 2.0, q * T * T
        r = sigma_x * sigma_x
        p00, p01, p11 = r, 0.0, 1.0
        k0 = k1 = 0.0
        for _ in range(100_000):
            # predict: P = A P A' + Q with A = [[1, a01], [0, a11]]
            m00 = p00 + 2 * a01 * p01 + a01 * a01 * p11 + q00
            m01 = a11 * (p01 + a01 * p11) + q01
            m11 = a11 * a11 * p11 + q11
            s = m00 + r
            n0, n1 = m00 / s, m01 / s
            p00, p01, p11 = (1 - n0) * m00, (1 - n0) * m01, m11 - n1 * m01
            if abs(n0 - k0) < 1e-15 and abs(n1 - k1) < 1e-12:
                break
            k0, k1 = n0, n1
        return n0, n1

    def reset(self) -> None:
        """Forget the state: the next sample starts it again (at rest, no innovation)."""
        self._started = False
        self.innovation_m = 0.0

    def _predicted(self, periods: int) -> tuple[float, float]:
        xp, vp, force = self.x_m, self.v_m_s, self._force_N
        a01, a11, bx, bv = self._a01, self._a11, self._bx, self._bv
        for _ in range(periods):
            xp, vp = xp + a01 * vp + bx * force, a11 * vp + bv * force
        return xp, vp

    def predicted_m(self, periods: int) -> float:
        """Where the cylinder is predicted ``periods`` after the last sample (force held), m; the state is
        not changed.  Before the first sample: 0."""
        return self._predicted(periods)[0] if self._started else 0.0

    def update(self, x_meas_m: float, force_N: float, periods: int = 1) -> tuple[float, float]:
        """One sample, ``periods`` after the previous one (more than 1: samples were lost on the way):
        the measured position and pressure force of this instant -> (x_hat, v_hat).

        The prediction covers every elapsed period (force held), so a lost sample
        does not show up as a jump in position and velocity.
        """
        if not self._started:
            self.x_m, self.v_m_s, self._started = x_meas_m, 0.0, True
        else:
            xp, vp = self._predicted(periods)
            innovation = self.innovation_m = x_meas_m - xp
            self.x_m = xp + self.gain_x * innovation
            self.v_m_s = vp + self.gain_v * innovation
        self._force_N = force_N
        return self.x_m, self.v_m_s
