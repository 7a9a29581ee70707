"""The companion's MAVLink 2 link: any transport, bound to one autopilot, signed if asked.

Connection URLs: :mod:`sanm_companion.mavlink.urls` (UDP in and out, TCP client and server,
serial ports; pymavlink's and MAVSDK's spellings). Transports, framing and flood limits:
:mod:`sanm_companion.mavlink.transport`. Every packet is framed and CRC-checked there,
decoded by the fast path (:mod:`sanm_companion.mavlink.fastpath`) or pymavlink, and, when a
key is given, its signature checked (:mod:`sanm_companion.mavlink.signing`).

**Binding** (``autopilot=(sysid, compid)``, what the daemon passes). The link takes MAVLink
only from that system and component; everything else is counted ``rx_other_system`` and
dropped. On UDP the link is also bound to an *address*: the first address a message of the
autopilot came from (with signing: a correctly signed message). From then on:

* datagrams from any other address are counted ``rx_other_address`` and dropped unparsed,
  and replies go to the bound address only;
* the bound address has its own socket (a *pinned* peer), so a flood from elsewhere can
  neither delay the autopilot's datagrams nor push them out of the kernel's queue;
* **the bound address never changes, except when the bound vehicle itself moves**: it has
  sent nothing for ``rebind_silence_s`` (the daemon passes the time after which it would
  call the vehicle lost) *and* a HEARTBEAT of the bound system and component (signed, when
  signing is on) arrives from the new address. That is an autopilot rebooted onto a new
  port, or a new DHCP address; in flight, a silence that long has already ended the
  flight (heartbeat lost, exit 3). A move is counted ``peer_moves`` and reported.

A message of the autopilot addressed to another system or component (its
``target_system``/``target_component`` neither 0 nor ours, e.g. the COMMAND_ACK of another
ground station's command) is counted ``rx_not_for_us`` and dropped.

Before the first message of the autopilot nothing is bound, so on an unauthenticated link the
first sender claiming the autopilot's ids wins: use signing where that matters. On TCP and
serial links there is no address: the link follows the connection (a TCP client reconnects,
a TCP server takes the next client once its client is gone), and binding is by ids (and
signature). Without ``autopilot`` (tools, tests) nothing is bound and a ``udpin`` link answers
whoever spoke last, as pymavlink does.

**Signing** (``signing=SigningState``): every packet sent is signed (``signing_link_id``);
every packet received must carry a good signature from a stream not replayed: unsigned
packets are counted ``rx_unsigned``, bad signatures ``rx_bad_signature``, old timestamps and
stale new streams ``rx_replayed``, and all are dropped.

Every message accepted and every packet sent goes to the tlog (if any), with a wall-clock
stamp; refused traffic is only counted (a flood would fill the disk). Nothing is opened in
the constructor; :meth:`MavlinkLink.open` opens the transport.
"""

from __future__ import annotations

import errno
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sanm_companion.mavlink import signing as sg  # noqa: E402
from sanm_companion.mavlink.fastpath import pack_message  # noqa: E402
from sanm_companion.mavlink.framing import PacketDecoder  # noqa: E402
from sanm_companion.mavlink.tlog_writer import TlogWriter  # noqa: E402
from sanm_companion.mavlink.transport import TransportError, UdpTransport, open_transport  # noqa: E402
from sanm_companion.mavlink.urls import ConnectionURL, URLError, parse_connection_url  # noqa: E402

__all__ = ["LinkError", "LinkCounters", "MavlinkLink", "parse_url", "LOW_PRIORITY_IDS"]

# what a busy serial/TCP link may drop: the companion's own telemetry (never setpoints,
# commands, heartbeats)
LOW_PRIORITY_IDS = (mavlink.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY, mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT)
_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT


class LinkError(OSError):
    """The link could not be opened (bad URL, port in use, no such device, bad key)."""


@dataclass
class LinkCounters:
    """What went in and out of a link (all counts).

    Attributes:
        rx_datagrams: datagrams (UDP) or reads (TCP, serial) taken from the transport.
        rx_messages: messages accepted (from the bound autopilot, signature good if signing).
        rx_bad: packets refused by the framer or decoder (CRC, unknown id, junk bytes).
        rx_truncated: datagrams that ended inside a packet.
        rx_other_system: good packets from another system or component.
        rx_not_for_us: messages of the autopilot addressed to another system or component
            (``target_system``/``target_component`` neither 0 nor ours: e.g. a COMMAND_ACK
            answering someone else's command).
        rx_other_address: datagrams (or packets) from an address other than the bound one.
        rx_unsigned, rx_bad_signature, rx_replayed: signing refusals (see the module docstring).
        rx_source_limited: datagrams not framed because one source had its share of a full batch.
        rx_kernel_dropped: datagrams the kernel dropped because the socket's queue was full.
        tx_messages: packets sent.
        tx_no_peer: packets not sent: no peer yet (``udpin``) or not connected.
        tx_errors: sends the operating system refused.
        tx_dropped_busy: telemetry not sent because a serial/TCP link had a backlog.
        peer_moves: times the bound address moved (see the module docstring).
        connects, disconnects: stream connections made and lost (TCP, serial).
    """

    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_truncated: int = 0
    rx_other_system: int = 0
    rx_not_for_us: int = 0
    rx_other_address: int = 0
    rx_unsigned: int = 0
    rx_bad_signature: int = 0
    rx_replayed: int = 0
    rx_source_limited: int = 0
    rx_kernel_dropped: int = 0
    tx_messages: int = 0
    tx_no_peer: int = 0
    tx_errors: int = 0
    tx_dropped_busy: int = 0
    peer_moves: int = 0
    connects: int = 0
    disconnects: int = 0


def parse_url(url: str, baud: int | None = None) -> ConnectionURL:
    """The :class:`ConnectionURL` of ``url``; LinkError (naming it) if it is not one."""
    try:
        return parse_connection_url(url, baud)
    except URLError as exc:
        raise LinkError(errno.EINVAL, str(exc)) from None


class MavlinkLink:
    """One MAVLink 2 link of the companion.

    Args:
        url: connection URL (see :mod:`sanm_companion.mavlink.urls`).
        source_system, source_component: ids of what this side sends (the companion is
            the vehicle's system id with MAV_COMP_ID_ONBOARD_COMPUTER, 191).
        tlog: optional :class:`TlogWriter`; every message accepted and packet sent is appended.
        wall_clock: wall time in s for receive stamps (default ``time.time``).
        baud: serial speed for a device given without one (``--baud``).
        autopilot: ``(sysid, compid)`` to bind to (see the module docstring); None: unbound.
        signing: an open :class:`~sanm_companion.mavlink.signing.SigningState`, or None.
        signing_link_id: this link's id in outgoing signatures.
        rebind_silence_s: silence of the bound address after which the vehicle may move, s.
        notify: called with one-line texts on connection events and address moves.
        clock: monotonic clock in s.

    Attributes:
        mav: the pymavlink encoder (source ids, sequence numbers) to build messages with.
        conn: the parsed URL; transport: its transport.
        peer: the bound (or, unbound, the last) address on UDP; None before and on streams.
        bound: True once the autopilot has been heard (ids, and address on UDP).
    """

    def __init__(self, url: str, *, source_system: int = 1,
                 source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                 tlog: TlogWriter | None = None, wall_clock: Callable[[], float] = time.time,
                 baud: int | None = None, autopilot: tuple[int, int] | None = None,
                 signing: sg.SigningState | None = None, signing_link_id: int = 0,
                 rebind_silence_s: float = 3.0, notify: Callable[[str], None] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.url = url
        self.conn = parse_url(url, baud)
        self.mode, self.host, self.port = self.conn.kind, self.conn.host, self.conn.port
        self.mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.autopilot = None if autopilot is None else (int(autopilot[0]), int(autopilot[1]))
        self.signing = signing
        self._signer = sg.Signer(signing, signing_link_id) if signing is not None else None
        self.rebind_silence_s = float(rebind_silence_s)
        self.notify = notify
        self.clock = clock
        self.tlog = tlog
        self.wall_clock = wall_clock
        self._decoder = PacketDecoder()
        self._fast = self._decoder.fast
        accept = self._accept_source if (self.autopilot is not None and self.conn.datagram) else None
        self.transport = open_transport(self.conn, notify=notify, clock=clock,
                                        low_priority_ids=LOW_PRIORITY_IDS, accept_source=accept)
        self._own = {k: 0 for k in ("rx_messages", "rx_other_system", "rx_not_for_us", "rx_other_address",
                                    "tx_messages", "tx_no_peer", "peer_moves")}
        self.peer: tuple[str, int] | None = None
        self.bound = False
        self._peer_rx_s = -float("inf")        # monotonic time the bound address last spoke
        self.last_rx_wall_s: float = float("nan")
        self._open = False

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> MavlinkLink:
        """Open the transport (non-blocking). Raises LinkError on failure."""
        if self._open:
            return self
        try:
            self.transport.open()
        except TransportError as exc:
            raise LinkError(exc.errno or 0, exc.strerror or str(exc)) from None
        self._open = True
        return self

    def close(self) -> None:
        if self._open:
            self.transport.close()
            self._open = False

    def __enter__(self) -> MavlinkLink:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def fileno(self) -> int:
        """One descriptor for select(): readable when :meth:`receive` has work."""
        if not self._open:
            raise LinkError("link is not open")
        return self.transport.fileno()

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port) (useful with port 0); the device for serial."""
        if not self._open:
            raise LinkError("link is not open")
        return self.transport.local_address

    @property
    def counters(self) -> LinkCounters:
        """:class:`LinkCounters`, now."""
        if self._open and isinstance(self.transport, UdpTransport):
            self.transport.refresh_kernel_drops()
        t, o, d = self.transport.counters, self._own, self._decoder.counts
        s = self.signing.counts if self.signing is not None else {}
        return LinkCounters(
            rx_datagrams=t["rx_datagrams"], rx_messages=o["rx_messages"],
            rx_bad=t["rx_bad_crc"] + t["rx_malformed"] + t["rx_unknown_id"] + d["malformed"] + d["unknown_id"],
            rx_truncated=t["rx_truncated"], rx_other_system=o["rx_other_system"], rx_not_for_us=o["rx_not_for_us"],
            rx_other_address=o["rx_other_address"] + t["rx_other_address"],
            rx_unsigned=s.get("unsigned", 0), rx_bad_signature=s.get("bad_signature", 0),
            rx_replayed=s.get("replayed", 0) + s.get("stale", 0), rx_source_limited=t["rx_source_limited"],
            rx_kernel_dropped=t["rx_kernel_dropped"], tx_messages=o["tx_messages"],
            tx_no_peer=o["tx_no_peer"] + t["tx_no_peer"], tx_errors=t["tx_errors"],
            tx_dropped_busy=t["tx_dropped_busy"] + t["tx_overflow"], peer_moves=o["peer_moves"],
            connects=t["connects"], disconnects=t["disconnects"])

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> bool:
        """Pack ``msg`` with this link's encoder and send it; False if not sent.

        The bytes are those of ``msg.pack(self.mav)`` (:func:`fastpath.pack_message`), signed
        if the link signs.
        """
        return self.send_packet(pack_message(self.mav, msg))

    def send_packet(self, packet: bytes) -> bool:
        """Send one packed MAVLink packet (built with :attr:`mav`); False if not sent.

        A packet is logged to the tlog only when it went out. The encoder's sequence number
        moves on for every packet handed in (pymavlink's ``pack`` leaves it to the sender),
        so receivers can count lost packets. With signing, the packet is signed here.
        """
        if not self._open:
            raise LinkError("link is not open")
        self.mav.seq = (self.mav.seq + 1) % 256
        if self.conn.datagram:
            dest = self.peer if self.conn.kind == "udpin" else None
            if dest is None and self.conn.kind == "udpin":
                self._own["tx_no_peer"] += 1
                return False
        else:
            dest = None
        if self._signer is not None:
            packet = self._signer.sign(packet)
        if not self.transport.send(packet, dest):
            return False
        self._own["tx_messages"] += 1
        if self.tlog is not None:
            self.tlog.write(packet)
        return True

    # ------------------------------------------------------------------ receiving
    def _accept_source(self, addr) -> bool:
        """The transport's filter on a shared-socket datagram's source (bound UDP links)."""
        if not self.bound or addr == self.peer:
            return True
        return self.clock() - self._peer_rx_s >= self.rebind_silence_s   # a move is possible

    def receive(self) -> list:
        """The messages accepted since the last call (never blocks); the rest is counted."""
        if not self._open:
            raise LinkError("link is not open")
        out = []
        for src, packet in self.transport.receive():
            m = self._take(src, packet)
            if m is not None:
                out.append(m)
        return out

    def _take(self, src, packet):
        o = self._own
        if packet[0] == 0xFD:
            sysid, compid = packet[5], packet[6]
        else:
            sysid, compid = packet[3], packet[4]
        ap = self.autopilot
        if ap is not None and (sysid != ap[0] or compid != ap[1]):
            o["rx_other_system"] += 1
            return None
        datagram = self.conn.datagram
        moving = False
        if datagram and ap is not None and self.bound and src != self.peer:
            heartbeat = packet[0] == 0xFD and packet[7] == _HEARTBEAT and packet[8] == 0 and packet[9] == 0
            if not heartbeat or self.clock() - self._peer_rx_s < self.rebind_silence_s:
                o["rx_other_address"] += 1
                return None
            moving = True
        if self.signing is not None and self.signing.check(packet, sysid, compid) != sg.SIGNED:
            return None
        m = self._decoder.decode(packet)
        if m is None:
            return None
        if ap is not None:
            ts, tc = getattr(m, "target_system", 0), getattr(m, "target_component", 0)
            if (ts and ts != self.mav.srcSystem) or (tc and tc != self.mav.srcComponent):
                o["rx_not_for_us"] += 1
                return None
        if datagram:
            if ap is None:
                if self.conn.kind == "udpin":
                    self.peer = src                   # unbound: answer whoever spoke last
            elif not self.bound or moving:
                self._bind(src, moving)
            self._peer_rx_s = self.clock()
        elif ap is not None and not self.bound:
            self.bound = True
        o["rx_messages"] += 1
        self.last_rx_wall_s = self.wall_clock()
        if self.tlog is not None:
            self.tlog.write(m.get_msgbuf())
        return m

    def _bind(self, addr, moving: bool) -> None:
        t = self.transport
        old = self.peer
        if moving and old is not None and isinstance(t, UdpTransport):
            t.unpin(old)
            self._own["peer_moves"] += 1
            if self.notify is not None:
                self.notify(f"{self.conn}: the autopilot moved from {old[0]}:{old[1]} to {addr[0]}:{addr[1]} "
                            f"(silent {self.clock() - self._peer_rx_s:.1f} s, then its HEARTBEAT from there)")
        self.peer = (str(addr[0]), int(addr[1]))
        self.bound = True
        if isinstance(t, UdpTransport):
            t.pin(self.peer)

    # ------------------------------------------------------------------ tools and tests
    def _parse(self, data: bytes) -> list:
        """The messages of one datagram, framed and decoded as received ones are (no binding)."""
        out = []
        for p in self.transport.framer.datagram(data):
            m = self._decoder.decode(p)
            if m is not None:
                out.append(m)
                self._own["rx_messages"] += 1
        if hasattr(self.transport, "_sync_frame_counts"):
            self.transport._sync_frame_counts()
        self.transport.counters["rx_datagrams"] += 1
        return out
