"""The encoder's sample clock in real time: the alive counter's steps unwrapped and checked against arrivals.

A 4-bit counter wraps after 16 periods, so a gap of a whole turn or more hides in its step; the arrival
times tell how many turns.  And a counter that runs ahead of the arrivals is no sample clock (a sender
skipping on its own).  Lock-step needs neither: its time is the counter alone.
"""
from __future__ import annotations

from collections.abc import Callable

__all__ = ["EncoderTimebase"]

#: a step that hides fewer turns than the clock allows is taken when the estimator predicts the sample clearly
#: better with it: its error below this fraction of the clock's pick's, and smaller by more than the floor (m;
#: 50 encoder counts; a turn at 1 kHz is 16 ms of motion, 0.16 mm at 10 mm/s)
TURN_ERROR_RATIO = 0.5
TURN_ERROR_FLOOR_M = 5e-5
#: counter against clock: encoder frames whose arrival sets the transport baseline before it is checked
CLOCK_LEARN_FRAMES = 50
#: ... then the baseline follows the arrivals at most this fast (s per s: 0.1 %, ten times a crystal's drift)
CLOCK_FOLLOW_RATE = 0.001


class EncoderTimebase:
    """The counter against the arrival clock, for one run (real time only)."""

    def __init__(self, period_s: float, modulus: int | None, *, ahead_s: float, predicted_m: Callable[[int], float],
                 fault_bound_m: Callable[[int], float], reacquire_periods: int) -> None:
        self.period_s, self.modulus = period_s, modulus
        #: a gap longer than this (the stale timeout) restarts the estimate: its prediction cannot pick a turn
        #: there, and trying every turn of an hour's gap cost a prediction per turn (seconds, in the loop)
        self.reacquire_periods = reacquire_periods
        #: an encoder counter that runs ahead of the arrival clock by more than this is implausible
        #: (daemon.stall_detect_s)
        self.ahead_s = ahead_s
        #: the estimator's predicted position after k periods, and the disagreement fault bound over k periods
        self.predicted_m, self.fault_bound_m = predicted_m, fault_bound_m
        self._offset_base_s: float | None = None  # arrival minus counter time of the fastest frames: the baseline
        self._offset_frames = 0

    def unwrapped(self, steps: int, x_m: float, now_s: float, last_arrival_s: float, sample_periods: int) -> int:
        """The periods since the last accepted sample, from a counter step of ``steps`` modulo the counter's
        range (real time): which whole turns the step hides.  ``sample_periods``: the encoder periods the
        counter has counted since the first sample (the core's DaemonCore.sample_periods).

        Before the transport baseline is known (the first CLOCK_LEARN_FRAMES frames): the arrival gap since the
        last frame; a turn needs all but a quarter of it in the gap beyond the step.  After: the most the
        arrival clock allows (the frame's instant no later than the baseline says, within
        ``daemon.stall_detect_s``), anchored, so no error carries over to the next frame; then every step with
        fewer turns (unless the clock's pick is beyond ``reacquire_periods``: the estimate restarts there) is
        tried against the estimator's prediction, and the best is taken when it predicts the
        sample clearly better (TURN_ERROR_RATIO, TURN_ERROR_FLOOR_M) or the clock's pick disagrees beyond the
        fault bound: a frame its sender sent late (its host stalled between building and sending it) looks a
        turn later than it is, but the cylinder did not move 16 periods' worth."""
        modulus, period = self.modulus, self.period_s
        base = self._offset_base_s
        if base is None or self._offset_frames < CLOCK_LEARN_FRAMES:
            turns = int(((now_s - last_arrival_s) / period - steps) / modulus + 0.25)
            return steps + turns * modulus if turns > 0 else steps
        most = int((now_s + self.ahead_s - base) / period) - sample_periods
        first = steps or modulus
        if first > most:
            return steps  # ahead of the clock: plausible() judges it
        chosen = first + (most - first) // modulus * modulus
        if chosen == first or chosen > self.reacquire_periods:
            return chosen
        predicted = self.predicted_m
        error = abs(x_m - predicted(chosen))
        best, best_error = chosen, error
        for candidate in range(first, chosen, modulus):
            e = abs(x_m - predicted(candidate))
            if e < best_error:
                best, best_error = candidate, e
        if best != chosen and (error > self.fault_bound_m(chosen) or (
                best_error < TURN_ERROR_RATIO * error and error - best_error > TURN_ERROR_FLOOR_M)):
            return best
        return chosen

    def plausible(self, steps: int, now_s: float, last_arrival_s: float, sample_periods: int) -> bool:
        """The counter against the clock (real time): the periods the counter claims, against the arrival
        time, may fall behind (a frame sent late) but not run ahead of the transport baseline by more than
        ``daemon.stall_detect_s`` (a counter skipping on its own: frames arrive 1 ms apart and claim 2).  The
        baseline is the arrival minus the counter time of the first frames' fastest, then follows at most
        CLOCK_FOLLOW_RATE (a sensor clock's drift)."""
        claimed = sample_periods + (steps or 1)
        offset = now_s - claimed * self.period_s
        base = self._offset_base_s
        if base is None or self._offset_frames < CLOCK_LEARN_FRAMES:
            self._offset_base_s = offset if base is None or offset < base else base
            self._offset_frames += 1
        elif offset < base - self.ahead_s:
            return False
        else:
            most = CLOCK_FOLLOW_RATE * (now_s - last_arrival_s)
            self._offset_base_s = base + max(-most, min(most, offset - base))
        return True
