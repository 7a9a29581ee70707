"""A MAVLink 2 endpoint over one UDP socket the bridge owns (non-blocking, select()-able).

URLs (the pymavlink spellings, with or without ``//``):

* ``udpout:HOST:PORT``: bind an ephemeral local port and send to HOST:PORT (how PX4
  SITL talks to 14540/14550). Whoever then sends valid MAVLink to the local port
  becomes the peer ("answer whoever speaks").
* ``udpin:HOST:PORT``: bind HOST:PORT and send to whoever spoke last (nothing before).

Each datagram is parsed on its own (a truncated datagram never corrupts the next one).
Counters: ``rx_datagrams``, ``rx_msgs``, ``rx_bad_crc``, ``rx_unknown_id``,
``rx_malformed`` (bad prefix, bad length, undecodable payload), ``rx_truncated``
(a datagram ending inside a packet), ``rx_oversize`` (datagram above 64 KiB is
impossible on UDP, so this stays 0 unless a caller feeds bytes directly),
``tx_msgs``, ``tx_errors``, ``peer_changes``.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

__all__ = ["LinkURL", "parse_url", "UdpEndpoint"]

MAX_DATAGRAM = 65535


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

    No I/O until :meth:`open`.
    """

    COUNTERS = ("rx_datagrams", "rx_msgs", "rx_bad_crc", "rx_unknown_id", "rx_malformed",
                "rx_truncated", "tx_msgs", "tx_errors", "peer_changes")

    def __init__(self, url: str, sysid: int, compid: int, name: str):
        self.url = parse_url(url)
        self.name = name
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self.sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None
        self.stats = {k: 0 for k in self.COUNTERS}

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
        """Read up to ``max_datagrams`` waiting datagrams; returns the valid messages.

        A valid message from a new address makes that address the peer.
        """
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
            msgs = self.parse_datagram(data)
            if msgs and addr != self.peer:
                self.peer = addr
                self.stats["peer_changes"] += 1
            out.extend(msgs)
        return out

    # ------------------------------------------------------------ send
    def send(self, msg) -> bool:
        """Pack and send one message to the peer; False if there is no peer or it failed."""
        if self.sock is None or self.peer is None:
            return False
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:
            self.stats["tx_errors"] += 1
            return False
        self.stats["tx_msgs"] += 1
        return True
