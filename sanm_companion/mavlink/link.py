"""A MAVLink 2 endpoint over UDP for the companion: non-blocking, counted, logged.

Connection URLs (pymavlink's spelling; ``udpin://`` and ``udpout://`` are accepted too):

* ``udpin:HOST:PORT``  bind ``HOST:PORT`` and answer whoever spoke last (the default
  ``udpin:0.0.0.0:14540`` is where PX4 SITL and sim-bridge send their API link).
* ``udpout:HOST:PORT`` send to a fixed peer from an ephemeral local port.

The socket is non-blocking: :meth:`MavlinkLink.receive` returns what has arrived and
never waits, so the caller's ``select`` loop owns all waiting. Each datagram is parsed
on its own (MAVLink over UDP never splits a packet across datagrams; a datagram holding
one good unsigned MAVLink 2 packet takes :mod:`sanm_companion.mavlink.fastpath`, the
rest pymavlink's parser, with the same result): a CRC error, an
unknown message id, junk, or a truncated packet is counted and dropped, and the
parser starts clean on the next datagram. Every good message received and every
message sent is appended to the tlog (if one is given) with a wall-clock stamp.

Nothing is opened in the constructor; :meth:`open` binds the socket.
"""

from __future__ import annotations

import errno
import os
import socket
import time
from dataclasses import dataclass
from typing import Callable, Optional

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sanm_companion.mavlink.fastpath import FastDecoder, pack_message  # noqa: E402
from sanm_companion.mavlink.tlog_writer import TlogWriter  # noqa: E402

__all__ = ["LinkError", "LinkCounters", "MavlinkLink", "parse_url"]

_MAX_DATAGRAM = 65535


class LinkError(OSError):
    """The link could not be opened (bad URL, port in use)."""


@dataclass
class LinkCounters:
    """What went in and out of a link (all counts).

    Attributes:
        rx_datagrams: datagrams read from the socket.
        rx_messages: good MAVLink messages parsed.
        rx_bad: packets refused by the parser (CRC, unknown id, junk bytes).
        rx_truncated: datagrams that ended inside a packet.
        tx_messages: messages sent.
        tx_no_peer: messages not sent because no peer had spoken yet (``udpin``).
        tx_errors: send calls the operating system refused.
    """

    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_truncated: int = 0
    tx_messages: int = 0
    tx_no_peer: int = 0
    tx_errors: int = 0


def parse_url(url: str) -> tuple[str, str, int]:
    """``"udpin:0.0.0.0:14540"`` -> ``("udpin", "0.0.0.0", 14540)``; LinkError if malformed."""
    text = url.strip()
    for mode in ("udpin", "udpout"):
        for sep in ("://", ":"):
            prefix = mode + sep
            if text.startswith(prefix):
                rest = text[len(prefix):]
                host, _, port = rest.rpartition(":")
                try:
                    port_n = int(port)
                except ValueError:
                    raise LinkError(f"connection URL {url!r}: port {port!r} is not a number") from None
                if not host or not 0 <= port_n <= 65535:
                    raise LinkError(f"connection URL {url!r}: expected {mode}:HOST:PORT")
                return mode, host, port_n
    raise LinkError(f"connection URL {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")


class MavlinkLink:
    """One MAVLink 2 UDP endpoint.

    Args:
        url: ``udpin:HOST:PORT`` or ``udpout:HOST:PORT`` (see the module docstring).
        source_system, source_component: ids of what this side sends (the companion is
            the vehicle's system id with MAV_COMP_ID_ONBOARD_COMPUTER, 191).
        tlog: optional :class:`TlogWriter`; every message in and out is appended.
        wall_clock: wall time in s for receive stamps (default ``time.time``).

    Attributes:
        mav: the pymavlink encoder (source ids, sequence numbers) to build messages with.
        counters: :class:`LinkCounters`.
        peer: address messages go to (``None`` until someone speaks on ``udpin``).
    """

    def __init__(self, url: str, *, source_system: int = 1,
                 source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                 tlog: Optional[TlogWriter] = None, wall_clock: Callable[[], float] = time.time):
        self.url = url
        self.mode, self.host, self.port = parse_url(url)
        self.mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._fast = FastDecoder()  # one good unsigned MAVLink 2 packet; the rest goes to pymavlink
        self.tlog = tlog
        self.wall_clock = wall_clock
        self.counters = LinkCounters()
        self.peer: Optional[tuple[str, int]] = None
        self.last_rx_wall_s: float = float("nan")
        self._sock: Optional[socket.socket] = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> "MavlinkLink":
        """Create and bind the socket (non-blocking). Raises LinkError on failure."""
        if self._sock is not None:
            return self
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if self.mode == "udpin":
                sock.bind((self.host, self.port))
            else:
                sock.bind(("0.0.0.0", 0))
                self.peer = (socket.gethostbyname(self.host), self.port)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise LinkError(exc.errno or 0, f"cannot open {self.url}: {exc.strerror or exc}") from None
        self._sock = sock
        return self

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "MavlinkLink":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def fileno(self) -> int:
        if self._sock is None:
            raise LinkError("link is not open")
        return self._sock.fileno()

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port); useful with port 0."""
        if self._sock is None:
            raise LinkError("link is not open")
        return self._sock.getsockname()

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> bool:
        """Pack ``msg`` with this link's encoder and send it; False if not sent.

        The bytes are those of ``msg.pack(self.mav)`` (:func:`fastpath.pack_message`).
        """
        return self.send_packet(pack_message(self.mav, msg))

    def send_packet(self, packet: bytes) -> bool:
        """Send one packed MAVLink packet (built with :attr:`mav`); False if not sent.

        A packet is logged to the tlog only when it went out. The encoder's sequence number
        moves on for every packet handed in (pymavlink's ``pack`` leaves it to the sender),
        so receivers can count lost packets.
        """
        if self._sock is None:
            raise LinkError("link is not open")
        self.mav.seq = (self.mav.seq + 1) % 256
        if self.peer is None:
            self.counters.tx_no_peer += 1
            return False
        try:
            self._sock.sendto(packet, self.peer)
        except OSError:
            self.counters.tx_errors += 1
            return False
        self.counters.tx_messages += 1
        if self.tlog is not None:
            self.tlog.write(packet)
        return True

    # ------------------------------------------------------------------ receiving
    def receive(self, max_datagrams: int = 256) -> list:
        """Read every datagram waiting (at most ``max_datagrams``); return the good messages.

        Never blocks. Bad packets are counted in :attr:`counters` and dropped.
        """
        if self._sock is None:
            raise LinkError("link is not open")
        out = []
        for _ in range(max_datagrams):
            try:
                data, addr = self._sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ICMP port unreachable reported on a later call
                if exc.errno in (errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH):
                    continue
                raise
            self.counters.rx_datagrams += 1
            if self.mode == "udpin":
                self.peer = addr
            self.last_rx_wall_s = self.wall_clock()
            out.extend(self._parse(data))
        return out

    def _parse(self, data: bytes) -> list:
        m = self._fast.decode(data)
        if m is not None:  # the same message pymavlink would return (see fastpath)
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
            self.counters.rx_messages += 1
            return [m]
        p = self._parser
        try:
            msgs = p.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed headers even when robust
            self.counters.rx_bad += 1
            msgs = []
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.counters.rx_bad += 1
                continue
            good.append(m)
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
        self.counters.rx_messages += len(good)
        if len(p.buf) - p.buf_index > 0:  # the datagram ended inside a packet
            self.counters.rx_truncated += 1
        # start the next datagram with a clean parser
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
        return good
