"""The codec: DBC signals <-> ``can.Message``, E2E protection, and the signal map that names the quantities.

Modules: :mod:`~hil.codec.codec` (the compiled :class:`Codec`), :mod:`~hil.codec.framecode`
(the per-message encode and decode functions it generates), :mod:`~hil.codec.e2e` (CRC and
alive counter), :mod:`~hil.codec.signals` (which message and signal carries each quantity).
"""
from hil.codec.codec import REJECT_REASONS, Codec

__all__ = ["Codec", "REJECT_REASONS"]
