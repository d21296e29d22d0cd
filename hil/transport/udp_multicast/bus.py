"""``hil_udp_multicast``: python-can's udp_multicast bus, same wire, with a lean per-frame path.

A python-can interface (entry point ``can.interface`` -> ``hil_udp_multicast``
in pyproject.toml; :func:`hil.transport.bus.open_bus` builds it directly, installed or
not).  It subclasses python-can's :class:`~can.interfaces.udp_multicast.UdpMulticastBus`
and keeps its socket set-up (group, port, hop limit, SO_TIMESTAMPNS), so it
interoperates both ways with a stock ``udp_multicast`` peer; what differs is
the per-frame path (python-can's own costs: docs/performance.md).  It overrides
only python-can's documented hooks (``_recv_internal``, ``_apply_filters``,
``send``, ``shutdown``, ``_detect_available_configs``); what it reads of the stock
class's state (the socket, its buffer sizes) python-can has no public name for:
``scripts/python-can-contract`` runs python-can's own suite against it:

* receive: one ``select`` on the socket's descriptor and one ``recvmsg`` (the
  kernel receive timestamp, wall clock, becomes ``Message.timestamp``, as in
  python-can), then :func:`hil.transport.udp_multicast.wire.unpack_canonical`; a datagram outside
  that lean layout takes :func:`hil.transport.udp_multicast.wire.unpack_any` (python-can's decode),
  and a malformed one raises :class:`hil.transport.malformed.MalformedFrame` (a
  ``can.CanOperationError``) naming what is wrong, which the loops count and drop;
* filters: python-can's ``_apply_filters`` hook attaches the kernel filter of
  :mod:`hil.transport.udp_multicast.kernel_filter` (own looped-back frames and unwanted IDs never leave
  the kernel); where that filter is exact for the filters set,
  ``_recv_internal`` says so and python-can skips its filtering in Python.
  Where it is not (masks it cannot express, too many IDs for its jumps, the
  kernel refuses it) the bus fails open: no kernel filter, python-can filters every frame, logged once;
* send: :func:`hil.transport.udp_multicast.wire.pack` (``pack_message``'s bytes) and python-can's ``sendto``.
"""
from __future__ import annotations

import logging
import select
import socket
import struct
from typing import Any

import can
from can import CanProtocol
from can.interfaces.udp_multicast import bus as stock

from hil.transport.udp_multicast import kernel_filter as udp_filter
from hil.transport.udp_multicast.wire import pack, unpack_any, unpack_canonical

__all__ = ["INTERFACE", "RECEIVE_BUFFER_BYTES", "PROFILE_KEYS", "UdpMulticastBus"]

log = logging.getLogger(__name__)

#: The interface name (python-can's own ``udp_multicast`` stays python-can's).
INTERFACE = "hil_udp_multicast"
#: The keys a bus profile may give it (its constructor's; can_filters come from the receive IDs).
PROFILE_KEYS = ("channel", "port", "hop_limit", "fd")

_TIMESPEC = struct.Struct("@ll").unpack   # struct timespec of the SO_TIMESTAMPNS control message


#: the receive buffer asked for: about a second of the bus's datagrams (the kernel's default holds some 60 ms of
#: a 1 kHz loop's traffic, so a process held off that long lost frames in its socket, seen as counter skips)
RECEIVE_BUFFER_BYTES = 4 << 20
_SO_RCVBUFFORCE = 33  # Linux (asm-generic/socket.h): beyond net.core.rmem_max, for root; the socket module lacks it


def _enlarge_receive_buffer(sock: socket.socket) -> None:
    """Best effort: root gets RECEIVE_BUFFER_BYTES, anyone else what net.core.rmem_max allows."""
    for option in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, RECEIVE_BUFFER_BYTES)
            return
        except OSError:
            continue


class UdpMulticastBus(stock.UdpMulticastBus):
    """python-can's udp_multicast bus with kernel ID filtering and a lean receive and send path.

    The arguments are python-can's (``channel`` the multicast group, ``port``,
    ``hop_limit``, ``fd``, ``can_filters``).  python-can hands an interface the
    whole bus configuration (can.rc, the ``CAN_*`` environment, a tool's
    ``--bitrate``): the other keys (``bitrate``, ``single_handle``, ...) mean
    nothing on IP multicast and are accepted and ignored, as python-can's own
    interfaces do.  Our bus profiles are checked key by key where they are read
    (:func:`hil.transport.bus.resolve_profile`).

    Example::

        bus = UdpMulticastBus(channel="239.74.163.2", hop_limit=0,
                              can_filters=[{"can_id": 0x110, "can_mask": 0x7FF, "extended": False}])
    """

    def __init__(self, channel: str = stock.UdpMulticastBus.DEFAULT_GROUP_IPv6, port: int = 43113,
                 hop_limit: int = 1, receive_own_messages: bool = False, fd: bool = True,
                 can_filters: can.typechecking.CanFilters | None = None, **kwargs: object) -> None:
        self._sock: socket.socket | None = None   # BusABC.__init__ sets the filters before the socket exists
        self._kernel_exact = False   # the kernel filter matches exactly what the filters set match
        self._filtered = False       # ... and no datagram queued before it was attached is left
        self._warned = False
        if kwargs:
            log.debug("%s: ignoring configuration keys that mean nothing on IP multicast: %s",
                      INTERFACE, ", ".join(sorted(kwargs)))
        super().__init__(channel=channel, port=port, hop_limit=hop_limit,
                         receive_own_messages=receive_own_messages, fd=fd, can_filters=can_filters, **kwargs)
        multicast = self._multicast
        if not multicast.timestamp_nanosecond:
            self.shutdown()
            raise can.CanInitializationError(f"{INTERFACE} needs SO_TIMESTAMPNS (Linux); use udp_multicast")
        self._sock = multicast._socket
        _enlarge_receive_buffer(self._sock)
        self._wait_on = [self._sock.fileno()]
        self._buffer_size = multicast.max_buffer
        self._ancillary_size = multicast.received_ancillary_buffer_size
        self._apply_filters(self._filters)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """Install the kernel filter for ``filters`` (python-can's hook; None: remove it)."""
        sock = self._sock
        if sock is None:
            return                   # applied at the end of __init__
        pairs = None if filters is None else udp_filter.exact_pairs(filters)
        try:
            if pairs is None:
                udp_filter.detach(sock)
            else:
                udp_filter.attach(sock, pairs)
        except (OSError, ValueError) as exc:
            udp_filter.detach(sock)  # an older filter must not drop what these filters want
            self._fail_open(f"the filter cannot be attached ({exc})")
            pairs = None
        else:
            if filters is not None and pairs is None:
                self._fail_open("the filters have masks narrower than an ID or no 'extended' key")
        self._kernel_exact = filters is None or pairs is not None
        # datagrams queued before the change passed the old filter (or none): exact once the queue was seen empty
        self._filtered = filters is None or (self._kernel_exact and not select.select([sock], (), (), 0)[0])

    def _fail_open(self, why: str) -> None:
        level = logging.DEBUG if self._warned else logging.WARNING
        self._warned = True
        log.log(level, "%s: no kernel receive filter: %s; python-can filters every frame", INTERFACE, why)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """One wait, one ``recvmsg``, the lean decode; ``(None, True)`` when ``timeout`` ran out.

        The second value is True for a frame in the lean layout while the kernel
        filter is exact (the program read its ID and flag where they are), False
        for any other frame, which python-can then filters in Python.
        """
        try:
            if not select.select(self._wait_on, (), (), timeout)[0]:
                self._filtered = self._kernel_exact   # the queue is empty: what comes next passed this filter
                return None, True
            datagram, ancillary, _, _ = self._sock.recvmsg(self._buffer_size, self._ancillary_size)
        except (OSError, ValueError) as exc:   # ValueError: shut down (select on a closed socket)
            raise can.CanOperationError(f"{INTERFACE}: cannot receive: {exc}") from exc
        try:
            [(level, kind, raw)] = ancillary
            seconds, nanoseconds = _TIMESPEC(raw)
        except (ValueError, struct.error):
            level = kind = None
        if kind != stock.SO_TIMESTAMPNS or level != socket.SOL_SOCKET:
            raise can.CanOperationError(f"{INTERFACE}: a datagram without its kernel receive timestamp "
                                        f"(control messages {ancillary!r})")
        timestamp = seconds + nanoseconds * 1e-9
        msg = unpack_canonical(datagram, timestamp)
        if msg is not None:
            return msg, self._filtered
        msg = unpack_any(datagram, timestamp)
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            return None, False       # as python-can: FD frames are dropped on a bus without FD
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """python-can's send with :func:`hil.transport.udp_multicast.wire.pack` (the same bytes as ``pack_message``)."""
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        self._multicast.send(pack(msg), timeout)

    def shutdown(self) -> None:
        """Close the socket; a later recv raises ``can.CanOperationError`` (never waits on a reused descriptor)."""
        super().shutdown()
        if self._sock is not None:
            self._wait_on = [self._sock]   # closed: select raises

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        return [{**config, "interface": INTERFACE} for config in stock.UdpMulticastBus._detect_available_configs()]
