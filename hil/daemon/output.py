"""The daemon's write side: the valve command and the controller status as frames of the signal map's messages
(ros2_control's command interfaces).  The core decides u and the state; this module only says them on the bus,
and remembers what it last said (the valve check's window, the watchdog's last command)."""
from __future__ import annotations

import can

from hil.codec import Codec
from hil.codec.binding import SignalBinding
from hil.daemon.lifecycle import Lifecycle

__all__ = ["CommandOutput"]


class CommandOutput:
    """Builds the command and status frames; one values dict per frame, refilled every period (no allocation
    beyond the codec's)."""

    def __init__(self, binding: SignalBinding, codec: Codec, u_window_V: list[float]) -> None:
        self._binding, self._codec = binding, codec
        self.message = binding.command_message
        self._encode = codec.encoder(self.message)
        self._command = binding.valve_V
        self._enable, self._echo = binding.enable, binding.encoder_counter_echo
        self._values: dict[str, float] = {k: 0.0 for k in (binding.valve_V.signal, self._enable, self._echo) if k}
        #: [low, high] of the commands sent since the valve's last status frame, V (the supervisor's valve check)
        self._u_window_V = u_window_V
        self.last: can.Message | None = None   # the last command frame built
        self.time_s: float | None = None       # when it was built (the caller's clock), None before the first
        self.enabled = False                   # whether it enabled the amplifier
        self.u_sent_V = 0.0                    # the valve voltage it carried, V

    def command(self, u_V: float, active: bool, counter: int | None, now_s: float) -> can.Message:
        """The valve command frame: ``u_V`` while ``active``, else zero with the amplifier disabled; the
        encoder counter echoed where the map has an echo."""
        self.time_s, self.enabled = now_s, active
        u_sent = u_V if active else 0.0
        self.u_sent_V = u_sent
        window = self._u_window_V
        if u_sent < window[0]:
            window[0] = u_sent
        elif u_sent > window[1]:
            window[1] = u_sent
        values = self._values
        key, scale, offset = self._command
        values[key] = (u_sent - offset) / scale
        if self._enable is not None:
            values[self._enable] = 1 if active else 0
        if self._echo is not None:
            values[self._echo] = counter or 0
        self.last = self._encode(values)
        return self.last

    def status(self, lifecycle: Lifecycle, error_m: float, overruns: int) -> can.Message | None:
        """The controller status frame (state, fault code, tracking error clamped to its signal's range, the
        overrun count saturated at the signal's maximum); None when the map has no status message."""
        b = self._binding
        if b.status_message is None:
            return None
        values: dict[str, float] = {}
        if b.lifecycle_state is not None:
            values[b.lifecycle_state] = int(lifecycle.state)
        if b.fault_code is not None:
            values[b.fault_code] = int(lifecycle.fault_code)
        if b.tracking_error is not None:
            lo, hi = b.tracking_error_range_m
            values[b.tracking_error.signal] = b.tracking_error.to_dbc(max(lo, min(hi, error_m)))
        if b.overrun_count is not None:
            values[b.overrun_count] = min(overruns, b.overrun_max)
        return self._codec.encode(b.status_message, values)
