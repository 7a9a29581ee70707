"""A MAVLink 2 endpoint over one UDP socket the bridge owns (non-blocking, select()-able).

URLs (the pymavlink spellings, with or without ``//``):

* ``udpout:HOST:PORT``: bind an ephemeral local port and send to HOST:PORT (how PX4
  SITL talks to 14540/14550).
* ``udpin:HOST:PORT``: bind HOST:PORT; nothing is sent before someone speaks.

On both, every address that sent a valid message addressed to this system (the
caller decides, :meth:`UdpEndpoint.heard`) in the last ``PEER_TIMEOUT_S`` also gets
everything ("answer whoever speaks"); a udpin link keeps its last peer even when it
falls silent. Traffic from an address that never sent anything for us (junk, other
systems) never redirects the link.

Each datagram is parsed on its own (a truncated datagram never corrupts the next one);
a datagram holding one good unsigned MAVLink 2 packet is decoded by
``sanm_companion.mavlink.fastpath`` (the same message, without pymavlink's byte-wise
framing), everything else by pymavlink.
Counters: ``rx_datagrams``, ``rx_msgs``, ``rx_bad_crc``, ``rx_unknown_id``,
``rx_malformed`` (bad prefix, bad length, undecodable payload), ``rx_truncated``
(a datagram ending inside a packet), ``rx_oversize`` (datagram above 64 KiB is
impossible on UDP, so this stays 0 unless a caller feeds bytes directly),
``tx_msgs``, ``tx_errors``, ``peer_changes``.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from sanm_companion.mavlink.fastpath import FastDecoder, pack, pack_message

__all__ = ["LinkURL", "parse_url", "UdpEndpoint"]

MAX_DATAGRAM = 65535
PEER_TIMEOUT_S = 10.0
MAX_PEERS = 8


@dataclass(frozen=True)
class LinkURL:
    """A parsed link URL: ``mode`` is ``"udpin"`` or ``"udpout"``; host and port."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_url(url: str) -> LinkURL:
    """Parse ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (``//`` after the colon allowed).

    Raises:
        ValueError: naming the URL and what is wrong with it.
    """
    text = url.strip()
    mode, sep, rest = text.partition(":")
    if not sep or mode not in ("udpin", "udpout"):
        raise ValueError(f"link URL {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    rest = rest[2:] if rest.startswith("//") else rest
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"link URL {url!r}: missing HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"link URL {url!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535 or (mode == "udpout" and port == 0):
        raise ValueError(f"link URL {url!r}: port {port} out of range")
    return LinkURL(mode, host, port)


class UdpEndpoint:
    """One MAVLink link: a UDP socket, a sender identity and a per-datagram parser.

    Args:
        url: link URL (see module docstring).
        sysid, compid: identity of outgoing messages.
        name: label used in statistics (``"api"``, ``"gcs"``).
        ignored_ids: message ids the caller never reads the fields of: a good packet of
            one comes back as ``fastpath.HeaderOnlyMessage`` (type, ids), not decoded.

    No I/O until :meth:`open`.
    """

    COUNTERS = ("rx_datagrams", "rx_msgs", "rx_bad_crc", "rx_unknown_id", "rx_malformed",
                "rx_truncated", "tx_msgs", "tx_errors", "peer_changes")

    def __init__(self, url: str, sysid: int, compid: int, name: str, ignored_ids=()):
        self.url = parse_url(url)
        self.name = name
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        # one good unsigned MAVLink 2 packet; the rest: pymavlink. Types the caller ignores
        # (ignored_ids, not addressed ones) are checked and counted but not decoded.
        self._fast = FastDecoder(header_only_ids=ignored_ids)
        self.sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None        # the configured udpout destination
        self.peers: dict[tuple[str, int], float] = {}   # address -> wall time last heard
        self.stats = {k: 0 for k in self.COUNTERS}
        self._dest_cache: list = []
        self._dest_cache_t: float | None = None

    # ------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Create and bind the socket."""
        host = socket.gethostbyname(self.url.host)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
            if self.url.mode == "udpin":
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind((host, self.url.port))
            else:
                s.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
                self.peer = (host, self.url.port)
            s.setblocking(False)
        except OSError:
            s.close()
            raise
        self.sock = s

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def fileno(self) -> int:
        """Socket descriptor, for select()."""
        assert self.sock is not None, "endpoint not open"
        return self.sock.fileno()

    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) the socket is bound to."""
        assert self.sock is not None, "endpoint not open"
        return self.sock.getsockname()

    # ------------------------------------------------------------ receive
    def parse_datagram(self, data: bytes) -> list:
        """Parse one datagram into valid messages; everything else is counted and dropped."""
        self.stats["rx_datagrams"] += 1
        m = self._fast.decode(data)
        if m is not None:      # the message pymavlink would return (sanm_companion.mavlink.fastpath)
            self.stats["rx_msgs"] += 1
            return [m]
        rx = self._rx
        good = []
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception:      # pymavlink raises on a few malformed inputs even when robust
            msgs = []
            self.stats["rx_malformed"] += 1
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                reason = str(getattr(m, "reason", ""))
                key = "rx_bad_crc" if "CRC" in reason else "rx_malformed"
                self.stats[key] += 1
            elif t.startswith("UNKNOWN"):
                self.stats["rx_unknown_id"] += 1
            else:
                good.append(m)
        if rx.buf_len() > 0:
            self.stats["rx_truncated"] += 1
        # start the next datagram with an empty parser
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False
        self.stats["rx_msgs"] += len(good)
        return good

    def receive(self, max_datagrams: int = 512) -> list:
        """Read up to ``max_datagrams`` waiting datagrams; returns ``(message, address)`` pairs."""
        out = []
        if self.sock is None:
            return out
        for _ in range(max_datagrams):
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:           # e.g. ICMP port unreachable reported on Linux
                continue
            out.extend((m, addr) for m in self.parse_datagram(data))
        return out

    def heard(self, addr: tuple[str, int], now_s: float | None = None) -> None:
        """Record that ``addr`` sent a valid message for us: it receives our traffic from now on."""
        now_s = time.monotonic() if now_s is None else now_s
        if addr not in self.peers:
            self._dest_cache_t = None
            self.stats["peer_changes"] += 1
            if len(self.peers) >= MAX_PEERS:
                del self.peers[min(self.peers, key=self.peers.get)]
        self.peers[addr] = now_s

    def destinations(self, now_s: float | None = None) -> list[tuple[str, int]]:
        """Where :meth:`send` goes now: the udpout peer and the addresses heard recently."""
        now_s = time.monotonic() if now_s is None else now_s
        out = [self.peer] if self.peer is not None else []
        recent = [a for a, t in self.peers.items() if now_s - t <= PEER_TIMEOUT_S]
        if not recent and self.peer is None and self.peers:      # udpin: keep the last one
            recent = [max(self.peers, key=self.peers.get)]
        out.extend(a for a in recent if a != self.peer)
        return out

    # ------------------------------------------------------------ send
    def send(self, msg) -> bool:
        """Pack and send one message to every destination; False if there is none or all failed.

        The bytes are those of ``msg.pack(self.mav)`` (``fastpath.pack_message``).
        """
        return self._send(msg, None)

    def send_fields(self, cls, fields) -> bool:
        """:meth:`send` of ``cls(*fields)`` without building the message object.

        Args:
            cls: pymavlink message class; fields: its fields in declaration order.
        """
        return self._send(cls, fields)

    def _send(self, msg_or_cls, fields) -> bool:
        if self.sock is None:
            return False
        now = time.monotonic()
        if self._dest_cache_t is None or now - self._dest_cache_t > 0.1:
            self._dest_cache = self.destinations(now)
            self._dest_cache_t = now
        if not self._dest_cache:
            return False
        if fields is None:
            buf = pack_message(self.mav, msg_or_cls)
        else:
            buf = pack(self.mav, msg_or_cls, fields)
        self.mav.seq = (self.mav.seq + 1) % 256
        ok = False
        for addr in self._dest_cache:
            try:
                self.sock.sendto(buf, addr)
                ok = True
            except OSError:
                self.stats["tx_errors"] += 1
        if ok:
            self.stats["tx_msgs"] += 1
        return ok
