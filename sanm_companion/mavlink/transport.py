"""The transports under every MAVLink link of the daemon and sim-bridge: UDP, TCP, serial.

One object per connection URL (:mod:`sanm_companion.mavlink.urls`), all with the same
shape: :meth:`open`, :meth:`close`, :meth:`fileno`, :meth:`receive` (never blocks; returns
``(source, packet)`` pairs of whole, CRC-checked MAVLink packets framed by
:class:`sanm_companion.mavlink.framing.Framer`) and :meth:`send`. Nothing is opened in a
constructor.

**One descriptor.** :meth:`fileno` is an epoll descriptor that becomes readable whenever any
socket, serial port or connection of the transport has something to do (data, a finished
connect, room to write a backlog), so the owner's ``select`` loop keeps a single descriptor
per link however the transport's sockets come and go (a TCP reconnect, a pinned peer).
The owner calls :meth:`receive` on every loop iteration (at least every few tens of ms):
reconnects and retries are timed there.

**UDP** (``udpin``, ``udpout``): each datagram is framed on its own. *Pinned peers*: the
owner may :meth:`UdpTransport.pin` the address of the peer it is bound to (the daemon's
autopilot, the bridge's controlling companion); the transport then opens a second socket
on the same local address, connected to that peer (``SO_REUSEPORT``; Linux hands a
datagram to the connected socket that matches its source), so the peer's datagrams queue
apart from everyone else's and a flood from other addresses can neither delay them nor
push them out of a full kernel queue. Pinned sockets are read first, up to
:data:`PINNED_BATCH` datagrams per call. The shared socket is read up to
:data:`SHARED_BATCH` datagrams per call; when a call fills that batch (a backlog: more
traffic than a link should carry) and holds more than one source, no source gets more than
:data:`SOURCE_SHARE` of it framed (the rest is counted ``rx_source_limited``), and the
shared socket rests for
:data:`REST_S` (``rx_rests``), so the work spent on it stays bounded whatever arrives;
the kernel drops what does not fit its queue, and those drops are counted too
(``rx_kernel_dropped``: the ``drops`` of our sockets in ``/proc/net/udp``, read when the
counters are, :meth:`UdpTransport.refresh_kernel_drops`). Pinning is checked once per process
with a loopback probe; a kernel that delivers a peer's datagrams elsewhere
(``pinning_supported()`` False) leaves every datagram on the shared socket. A pinned socket
is connected, so the kernel reports a peer that stopped listening (ICMP port unreachable)
on the next send to it, and that send does not happen; the packet is sent again once
(``tx_peer_refused``), so what goes out, and the tlog of it, does not lose every other
packet while the peer is gone.
A ``udpin`` port already bound by another process is refused at :meth:`open` even though
our sockets use ``SO_REUSEPORT``, by a probe bind without it. (``SO_REUSEPORT`` lets
another process *of the same user* bind the port too; such a process can read our memory
anyway.)

**TCP** (``tcp`` client, ``tcpin`` server) and **serial** are byte streams framed across
reads, at most :data:`STREAM_READ_BYTES` per call. The client reconnects when the
connection drops or is refused: at once after a connection that lasted a second or more,
else after 0.25, 0.5, 1, 2, 2 ... s (``connects``, ``disconnects``, ``connect_failures``; a
series of failures is reported once); the server keeps one client at a time and closes
any other connection at once (``connections_refused``); a serial port that fails (a USB
adapter unplugged) is reopened every second. Serial goes through pyserial for opening and
configuring the port (raw mode, speed, RTS/CTS, an exclusive lock) and through the
descriptor itself, non-blocking, for reading and writing.

**Sending on a stream** never blocks: what the descriptor does not take is kept (at most
:data:`TX_MAX_BYTES`) and written as room appears. Packets of ``low_priority_ids`` (the
owner's telemetry, e.g. DEBUG_FLOAT_ARRAY) are dropped (``tx_dropped_busy``) while more than
``high_water`` bytes wait (ours plus the driver's output queue): a serial port's default
high water is 20 ms of its line rate, so a setpoint never waits behind more than 20 ms of
telemetry on a UART that cannot carry it all.
"""

from __future__ import annotations

import array
import errno
import fcntl
import os
import select
import socket
import termios
import time
from collections.abc import Callable
from typing import Any

from sanm_companion.mavlink.framing import Framer, packet_msg_id
from sanm_companion.mavlink.urls import ConnectionURL

__all__ = ["TransportError", "Transport", "UdpTransport", "TcpClientTransport", "TcpServerTransport",
           "SerialTransport", "open_transport", "pinning_supported", "TRANSPORT_COUNTERS",
           "SHARED_BATCH", "PINNED_BATCH", "SOURCE_SHARE", "REST_S", "STREAM_READ_BYTES", "TX_MAX_BYTES"]

SHARED_BATCH = 256          # datagrams read from a UDP link's shared socket per receive()
PINNED_BATCH = 512          # datagrams read from each pinned peer's socket per receive()
SOURCE_SHARE = 128          # datagrams one source may have framed out of a full shared batch
PIN_DRAIN_BATCHES = 4       # after a pin, shared batches read before the pinned socket (order kept)
REST_S = 0.005              # after a full shared batch, the shared socket rests this long
MAX_PINS = 4                # pinned peers per UDP link
STREAM_READ_BYTES = 65536   # bytes read from a stream per receive()
TX_MAX_BYTES = 1 << 18      # unsent bytes kept on a stream before packets are refused
RECONNECT_DELAYS_S = (0.0, 0.25, 0.5, 1.0, 2.0)
SERIAL_REOPEN_S = 1.0
_MAX_DATAGRAM = 65535

TRANSPORT_COUNTERS = (
    "rx_datagrams", "rx_pinned", "rx_bytes", "rx_packets", "rx_bad_crc", "rx_unknown_id", "rx_malformed",
    "rx_truncated",
    "rx_other_address", "rx_source_limited", "rx_rests", "rx_kernel_dropped",
    "tx_packets", "tx_bytes", "tx_errors", "tx_no_peer", "tx_dropped_busy", "tx_overflow", "tx_peer_refused",
    "connects", "disconnects", "connect_failures", "connections_refused", "pins")


class TransportError(OSError):
    """A transport that could not be opened (port in use, no such device, bad host)."""


class _Poller:
    """An epoll set with registration bookkeeping (the transport's one descriptor)."""

    def __init__(self) -> None:
        self.ep = select.epoll()
        self.events: dict[int, int] = {}

    def set(self, fd: int, events: int) -> None:
        old = self.events.get(fd)
        if old == events:
            return
        if old is None:
            self.ep.register(fd, events)
        else:
            self.ep.modify(fd, events)
        self.events[fd] = events

    def drop(self, fd: int) -> None:
        if self.events.pop(fd, None) is not None:
            try:
                self.ep.unregister(fd)
            except (OSError, ValueError):
                pass

    def close(self) -> None:
        self.ep.close()
        self.events.clear()


class Transport:
    """Common part: counters, the framer, the poller, notifications.

    Args:
        url: the parsed :class:`ConnectionURL`.
        notify: called with a one-line text on connection events (connected, lost, refused).
        clock: monotonic clock in s (timers: rests, reconnects).
    """

    datagram = False

    def __init__(self, url: ConnectionURL, notify: Callable[[str], None] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.url = url
        self.notify = notify
        self.clock = clock
        self.counters = {k: 0 for k in TRANSPORT_COUNTERS}
        self.framer = Framer()
        self._poller: _Poller | None = None

    # the framer's counts are the transport's
    def _sync_frame_counts(self) -> None:
        c, f = self.counters, self.framer.counts
        c["rx_bad_crc"], c["rx_unknown_id"] = f["bad_crc"], f["unknown_id"]
        c["rx_malformed"], c["rx_truncated"], c["rx_packets"] = f["malformed"], f["truncated"], f["packets"]

    def _say(self, text: str) -> None:
        if self.notify is not None:
            try:
                self.notify(text)
            except Exception:   # a reporting failure never breaks the link
                pass

    def fileno(self) -> int:
        """The epoll descriptor to select() on (readable when :meth:`receive` has work)."""
        return self._poll().ep.fileno()

    def _poll(self) -> _Poller:
        """The epoll set of an open transport (TransportError when it is not open)."""
        p = self._poller
        if p is None:
            raise TransportError(f"{self.url}: not open")
        return p

    @property
    def is_open(self) -> bool:
        return self._poller is not None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    # ---- what every transport does (the subclasses implement it)
    def open(self) -> Transport:
        """Bind, connect or open the device (idempotent); TransportError if it cannot."""
        raise NotImplementedError

    def close(self) -> None:
        """Release everything (idempotent)."""
        raise NotImplementedError

    def receive(self) -> list:
        """The MAVLink packets that arrived since the last call, never blocking: a list of
        ``(source address, packet bytes)``."""
        raise NotImplementedError

    def send(self, packet: bytes, dest=None, low_priority: bool = False) -> bool:
        """Queue or send one framed packet (to ``dest`` on a datagram link); False if dropped."""
        raise NotImplementedError

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port); TransportError when not open."""
        raise NotImplementedError


# ====================================================================== UDP
_PINNING: bool | None = None


def pinning_supported() -> bool:
    """Whether this kernel gives a connected SO_REUSEPORT UDP socket its peer's datagrams and
    leaves the others to the unconnected one (checked once per process on loopback)."""
    global _PINNING
    if _PINNING is None:
        _PINNING = _probe_pinning()
    return _PINNING


def _probe_pinning() -> bool:
    if not hasattr(socket, "SO_REUSEPORT"):
        return False
    socks = []
    try:
        def mk():
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            return s
        shared = mk()
        shared.bind(("127.0.0.1", 0))
        local = shared.getsockname()
        peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        socks += [peer, other]
        peer.bind(("127.0.0.1", 0))
        other.bind(("127.0.0.1", 0))
        pinned = mk()
        pinned.bind(local)
        pinned.connect(peer.getsockname())
        for _k in range(8):
            peer.sendto(b"p", local)
            other.sendto(b"o", local)
        got = {"shared": b"", "pinned": b""}
        deadline = time.monotonic() + 0.5
        for name, s in (("shared", shared), ("pinned", pinned)):
            s.settimeout(0.05)
            while len(got[name]) < 8 and time.monotonic() < deadline:
                try:
                    got[name] += s.recv(16)
                except (TimeoutError, BlockingIOError):
                    continue
        return got["shared"] == b"o" * 8 and got["pinned"] == b"p" * 8
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def _udp_drops(inodes: set) -> int:
    """Sum of the ``drops`` column of ``/proc/net/udp`` over sockets with these inodes (-1: unknown)."""
    total = 0
    try:
        with open("/proc/net/udp") as f:
            next(f)
            for line in f:
                parts = line.split()
                if len(parts) > 12 and int(parts[9]) in inodes:
                    total += int(parts[12])
    except (OSError, ValueError, StopIteration):
        return -1
    return total


def _is_loopback(host: str) -> bool:
    return host.startswith("127.") or host == "localhost"


class UdpTransport(Transport):
    """``udpin`` / ``udpout`` (see the module docstring).

    Args:
        url, notify, clock: see :class:`Transport`.
        accept_source: optional ``addr -> bool``: datagrams from addresses it refuses are
            counted ``rx_other_address`` and dropped unframed (the daemon's binding).

    Attributes:
        default_peer: the ``udpout`` destination (None for ``udpin``).
    """

    datagram = True

    def __init__(self, url: ConnectionURL, notify=None, clock=time.monotonic,
                 accept_source: Callable[[tuple], bool] | None = None):
        super().__init__(url, notify, clock)
        self.accept_source = accept_source
        self.default_peer: tuple[str, int] | None = None
        self._sock: socket.socket | None = None
        self._pins: dict[tuple[str, int], socket.socket] = {}
        self._shared_first = 0         # set by pin(): shared batches to read before the pinned ones
        self._pin_fds: dict[int, tuple[str, int]] = {}
        self._reuseport = False
        self._rest_until = -1.0
        self._buf = bytearray(_MAX_DATAGRAM)
        self._closed_drops = 0     # kernel drops of sockets already closed (unpinned)
        self._late: list = []      # packets read from a socket being unpinned

    def open(self) -> UdpTransport:
        if self._sock is not None:
            return self
        u = self.url
        try:
            host = socket.gethostbyname(u.host) if u.host else "0.0.0.0"
        except OSError as exc:
            raise TransportError(errno.EINVAL, f"cannot open {u}: host {u.host!r}: {exc}") from None
        self._reuseport = pinning_supported()
        if u.kind == "udpin" and u.port and self._reuseport:
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                probe.bind((host, u.port))         # without SO_REUSEPORT: fails if anyone holds it
            except OSError as exc:
                raise TransportError(exc.errno or 0, f"cannot open {u}: {exc.strerror or exc}") from None
            finally:
                probe.close()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
            if self._reuseport:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            if u.kind == "udpin":
                s.bind((host, u.port))
            else:
                s.bind(("127.0.0.1" if _is_loopback(host) else "0.0.0.0", 0))
                self.default_peer = (host, u.port)
            s.setblocking(False)
        except OSError as exc:
            s.close()
            raise TransportError(exc.errno or 0, f"cannot open {u}: {exc.strerror or exc}") from None
        self._sock = s
        self._poller = _Poller()
        self._poll().set(s.fileno(), select.EPOLLIN)
        return self

    def close(self) -> None:
        for addr in list(self._pins):
            self.unpin(addr)
        if self._sock is not None:
            self.refresh_kernel_drops()
            self._sock.close()
            self._sock = None
        if self._poller is not None:
            self._poller.close()
            self._poller = None

    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise TransportError(f"{self.url}: not open")
        return self._sock.getsockname()

    @property
    def connected(self) -> bool:
        return self._sock is not None

    @property
    def pinned(self) -> tuple:
        """Addresses with their own socket."""
        return tuple(self._pins)

    def pin(self, addr: tuple[str, int]) -> bool:
        """Give ``addr``'s datagrams their own queue (see the module docstring); False if not
        possible (pinning unsupported, too many pins)."""
        addr = (str(addr[0]), int(addr[1]))
        if addr in self._pins:
            return True
        if not self._reuseport or self._sock is None or len(self._pins) >= MAX_PINS:
            return False
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
            s.bind(self._sock.getsockname())
            s.connect(addr)
            s.setblocking(False)
        except OSError:
            s.close()
            return False
        self._pins[addr] = s
        self._shared_first = PIN_DRAIN_BATCHES
        self._pin_fds[s.fileno()] = addr
        self._poll().set(s.fileno(), select.EPOLLIN)
        self.counters["pins"] += 1
        return True

    def unpin(self, addr: tuple[str, int]) -> None:
        """Back to the shared socket for ``addr`` (datagrams already queued for it are read first)."""
        s = self._pins.pop(addr, None)
        if s is None:
            return
        out: list = []
        self._read_pinned(addr, s, out)       # nothing queued is lost
        self._late += out
        self._closed_drops += max(0, _udp_drops({os.fstat(s.fileno()).st_ino}))
        self._pin_fds.pop(s.fileno(), None)
        self._poll().drop(s.fileno())
        s.close()

    def _read_pinned(self, addr, s, out) -> None:
        c = self.counters
        buf = self._buf
        for _ in range(PINNED_BATCH):
            try:
                n = s.recv_into(buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:      # ICMP port unreachable of an earlier send (connected socket)
                continue
            c["rx_datagrams"] += 1
            c["rx_pinned"] += 1
            c["rx_bytes"] += n
            for p in self.framer.datagram(bytes(buf[:n])):
                out.append((addr, p))

    def receive(self) -> list:
        """Pinned peers first, then the shared socket within its budget; never blocks."""
        if self._sock is None:
            raise TransportError(f"{self.url}: not open")
        out, self._late = self._late, []
        if self._shared_first > 0:
            # a peer was pinned since the last call: what it sent before is still queued on
            # the shared socket, so that queue is read first until it is empty (at most
            # PIN_DRAIN_BATCHES calls, and not while a flood rests it); the peer's datagrams
            # then come out in the order it sent them
            self._shared_first -= 1
            out = self._read_shared(out)
            if self._shared_first > 0:
                return out
        for addr, s in list(self._pins.items()):
            self._read_pinned(addr, s, out)
        return self._read_shared(out)

    def _read_shared(self, out: list) -> list:
        """The shared socket's part of :meth:`receive`: one batch within its budget."""
        s = self._sock
        if s is None:
            raise TransportError(f"{self.url}: not open")
        now = self.clock()
        if self._rest_until >= 0.0:
            if now < self._rest_until:
                self._shared_first = 0       # a flood: no order kept across the pin
                self._sync_frame_counts()
                return out
            self._rest_until = -1.0
            self._poll().set(s.fileno(), select.EPOLLIN)
        batch = []
        buf = self._buf
        c = self.counters
        for _ in range(SHARED_BATCH):
            try:
                n, addr = s.recvfrom_into(buf)
                data = bytes(buf[:n])
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            batch.append((addr, data))
        c["rx_datagrams"] += len(batch)
        full = len(batch) == SHARED_BATCH
        if not full:
            self._shared_first = 0           # the shared queue is empty now
        share = False
        if full:        # a backlog: rest, and share the batch out between its sources
            self._rest_until = now + REST_S
            c["rx_rests"] += 1
            self._poll().set(s.fileno(), 0)
            first = batch[0][0]
            share = any(a != first for a, _ in batch)   # one source alone has no one to share with
            used: dict = {}
        accept = self.accept_source
        for addr, data in batch:
            c["rx_bytes"] += len(data)
            if accept is not None and not accept(addr):
                c["rx_other_address"] += 1
                continue
            if share:
                k = used.get(addr, 0) + 1
                used[addr] = k
                if k > SOURCE_SHARE:
                    c["rx_source_limited"] += 1
                    continue
            for p in self.framer.datagram(data):
                out.append((addr, p))
        self._sync_frame_counts()
        return out

    def refresh_kernel_drops(self) -> int:
        """Update and return ``rx_kernel_dropped``: datagrams the kernel dropped on our sockets
        because their queue was full (Linux ``/proc/net/udp``; unchanged where unreadable)."""
        if self._sock is not None:
            inodes = {os.fstat(self._sock.fileno()).st_ino}
            inodes.update(os.fstat(ps.fileno()).st_ino for ps in self._pins.values())
            d = _udp_drops(inodes)
            if d >= 0:
                self.counters["rx_kernel_dropped"] = self._closed_drops + d
        return self.counters["rx_kernel_dropped"]

    def frame_datagram(self, data: bytes) -> list:
        """The packets of one datagram (counted as received ones are); for tests and tools."""
        out = self.framer.datagram(data)
        self._sync_frame_counts()
        return out

    def send(self, packet: bytes, dest=None, low_priority: bool = False) -> bool:
        """Send one packet to ``dest`` (default: the ``udpout`` peer); False if not sent."""
        if self._sock is None:
            raise TransportError(f"{self.url}: not open")
        if dest is None:
            dest = self.default_peer
        if dest is None:
            self.counters["tx_no_peer"] += 1
            return False
        try:
            ps = self._pins.get(dest)
            if ps is None:
                self._sock.sendto(packet, dest)
            else:
                try:
                    ps.send(packet)
                except ConnectionRefusedError:
                    # a pinned (connected) socket reports the ICMP port-unreachable of an
                    # EARLIER datagram on the next send, which it then does not send: this
                    # packet is not the one refused, so it goes out now (once)
                    self.counters["tx_peer_refused"] += 1
                    ps.send(packet)
        except OSError:
            self.counters["tx_errors"] += 1
            return False
        self.counters["tx_packets"] += 1
        self.counters["tx_bytes"] += len(packet)
        return True


# ====================================================================== streams
def _outq(fd: int) -> int:
    """Bytes the driver still holds to send (TIOCOUTQ = SIOCOUTQ on Linux); 0 if unknown."""
    try:
        b = array.array("i", [0])
        fcntl.ioctl(fd, termios.TIOCOUTQ, b, True)
        return int(b[0])
    except OSError:
        return 0


class _StreamTransport(Transport):
    """Reading, framing and buffered writing of one byte-stream descriptor at a time."""

    _empty_read_is_eof = True          # a socket; a serial port says so with an error (EIO)

    def __init__(self, url, notify=None, clock=time.monotonic, low_priority_ids=(), high_water: int = 32768):
        super().__init__(url, notify, clock)
        self.low_priority_ids = frozenset(int(i) for i in low_priority_ids)
        self.high_water = int(high_water)
        self._fd: int | None = None
        self._tx = bytearray()
        self.conn_id = 0          # the source of packets: one number per connection

    @property
    def connected(self) -> bool:
        return self._fd is not None

    def _attach(self, fd: int) -> None:
        self._fd = fd
        self.conn_id += 1
        self.framer.reset()
        self._tx.clear()
        self._poll().set(fd, select.EPOLLIN)

    def _detach(self) -> int | None:
        fd, self._fd = self._fd, None
        if fd is not None:
            self._poll().drop(fd)
        self._tx.clear()
        self.framer.reset()
        return fd

    def _lost(self, why: str) -> None:     # subclasses close the descriptor and plan the retry
        raise NotImplementedError

    def _read(self, out: list) -> None:
        fd = self._fd
        if fd is None:
            return
        got = 0
        c = self.counters
        while got < STREAM_READ_BYTES:
            try:
                data = os.read(fd, STREAM_READ_BYTES - got)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self._sync_frame_counts()
                self._lost(exc.strerror or str(exc))
                return
            if not data:
                if not self._empty_read_is_eof:   # a tty in raw mode (VMIN 0) reads 0 bytes when idle
                    break
                self._sync_frame_counts()
                self._lost("closed by the other side")
                return
            got += len(data)
            c["rx_datagrams"] += 1
            c["rx_bytes"] += len(data)
            src = self.conn_id
            for p in self.framer.feed(data):
                out.append((src, p))
        self._sync_frame_counts()

    def _flush(self) -> None:
        fd = self._fd
        if fd is None or not self._tx:
            return
        try:
            n = os.write(fd, self._tx)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._lost(exc.strerror or str(exc))
            return
        if n:
            del self._tx[:n]
        self._poll().set(fd, select.EPOLLIN | (select.EPOLLOUT if self._tx else 0))

    def backlog(self) -> int:
        """Bytes waiting to go out: ours plus the driver's output queue."""
        return len(self._tx) + (_outq(self._fd) if self._fd is not None else 0)

    def send(self, packet: bytes, dest=None, low_priority: bool | None = None) -> bool:
        """Queue one packet on the connection (``dest`` is ignored: one peer); False if not sent."""
        c = self.counters
        if self._fd is None:
            c["tx_no_peer"] += 1
            return False
        if low_priority is None:
            low_priority = packet_msg_id(packet) in self.low_priority_ids
        if low_priority and self.backlog() > self.high_water:
            c["tx_dropped_busy"] += 1
            return False
        if len(self._tx) + len(packet) > TX_MAX_BYTES:
            c["tx_overflow"] += 1
            return False
        self._tx += packet
        self._flush()
        if self._fd is None:      # the write found the connection gone
            c["tx_errors"] += 1
            return False
        c["tx_packets"] += 1
        c["tx_bytes"] += len(packet)
        return True


class TcpClientTransport(_StreamTransport):
    """``tcp:HOST:PORT``: connects, and reconnects whenever the connection drops or fails."""

    def __init__(self, url, notify=None, clock=time.monotonic, low_priority_ids=(), high_water: int = 32768):
        super().__init__(url, notify, clock, low_priority_ids, high_water)
        self._sock: socket.socket | None = None
        self._connecting: socket.socket | None = None
        self._addr: tuple[str, int] | None = None
        self._retry_at = 0.0
        self._failures = 0
        self._ever = False
        self._said_down = False       # a loss or failure was reported: report the next connect
        self._connected_at = 0.0

    def open(self) -> TcpClientTransport:
        if self._poller is not None:
            return self
        u = self.url
        try:
            self._addr = (socket.gethostbyname(u.host), u.port)
        except OSError as exc:
            raise TransportError(errno.EINVAL, f"cannot open {u}: host {u.host!r}: {exc}") from None
        self._poller = _Poller()
        self._retry_at = self.clock()
        self._start_connect()
        return self

    def close(self) -> None:
        if self._connecting is not None:
            self._poll().drop(self._connecting.fileno())
            self._connecting.close()
            self._connecting = None
        if self._sock is not None:
            self._detach()
            self._sock.close()
            self._sock = None
        if self._poller is not None:
            self._poller.close()
            self._poller = None

    def _start_connect(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        assert self._addr is not None   # open() resolved it
        err = s.connect_ex(self._addr)
        if err not in (0, errno.EINPROGRESS, errno.EAGAIN):
            s.close()
            self._failed(os.strerror(err))
            return
        self._connecting = s
        self._poll().set(s.fileno(), select.EPOLLOUT)

    def _failed(self, why: str) -> None:
        self.counters["connect_failures"] += 1
        if self._failures == 0:
            self._say(f"{self.url}: cannot connect ({why}); retrying")
            self._said_down = True
        self._failures += 1
        delay = RECONNECT_DELAYS_S[min(self._failures, len(RECONNECT_DELAYS_S) - 1)]
        self._retry_at = self.clock() + delay

    def _progress(self) -> None:
        s = self._connecting
        if s is None:
            if self._sock is None and self.clock() >= self._retry_at:
                self._start_connect()
            return
        _, w, _ = select.select([], [s], [], 0)
        if not w:
            return
        err = s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        self._poll().drop(s.fileno())
        self._connecting = None
        if err:
            s.close()
            self._failed(os.strerror(err))
            return
        self._sock = s
        self.counters["connects"] += 1
        self._connected_at = self.clock()
        self._attach(s.fileno())
        if self._said_down or not self._ever:
            self._say(f"{self.url}: {'re' if self._ever else ''}connected")
            self._said_down = False
        self._ever = True

    def _lost(self, why: str) -> None:
        self._detach()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self.counters["disconnects"] += 1
        if self.clock() - self._connected_at >= 1.0:      # a connection that worked: at once
            self._failures = 0
            self._say(f"{self.url}: connection lost ({why}); reconnecting")
            self._said_down = True
        else:                                              # closed at once: back off, say it once
            if self._failures == 0:
                self._say(f"{self.url}: connection closed at once ({why}); retrying")
                self._said_down = True
            self._failures += 1
        self._retry_at = self.clock() + RECONNECT_DELAYS_S[min(self._failures, len(RECONNECT_DELAYS_S) - 1)]

    def receive(self) -> list:
        if self._poller is None:
            raise TransportError(f"{self.url}: not open")
        self._progress()
        out: list = []
        if self._fd is not None:
            self._flush()
            self._read(out)
        if self._sock is None and self._connecting is None:
            self._progress()              # a drop just now: the first retry is immediate
        return out

    @property
    def local_address(self) -> tuple[str, int]:
        s = self._sock or self._connecting
        return s.getsockname() if s is not None else ("", 0)


class TcpServerTransport(_StreamTransport):
    """``tcpin:HOST:PORT``: listens; one client at a time, any other connection closed at once."""

    def __init__(self, url, notify=None, clock=time.monotonic, low_priority_ids=(), high_water: int = 32768):
        super().__init__(url, notify, clock, low_priority_ids, high_water)
        self._listen: socket.socket | None = None
        self._client: socket.socket | None = None
        self.client_address: tuple[str, int] | None = None

    def open(self) -> TcpServerTransport:
        if self._listen is not None:
            return self
        u = self.url
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((socket.gethostbyname(u.host) if u.host else "0.0.0.0", u.port))
            s.listen(4)
            s.setblocking(False)
        except OSError as exc:
            s.close()
            raise TransportError(exc.errno or 0, f"cannot open {u}: {exc.strerror or exc}") from None
        self._listen = s
        self._poller = _Poller()
        self._poll().set(s.fileno(), select.EPOLLIN)
        return self

    def close(self) -> None:
        self._drop_client()
        if self._listen is not None:
            self._listen.close()
            self._listen = None
        if self._poller is not None:
            self._poller.close()
            self._poller = None

    def _drop_client(self) -> None:
        if self._client is not None:
            self._detach()
            self._client.close()
            self._client = None
            self.client_address = None

    def _lost(self, why: str) -> None:
        addr = self.client_address
        self._drop_client()
        self.counters["disconnects"] += 1
        who = f"{addr[0]}:{addr[1]}" if addr is not None else "?"
        self._say(f"{self.url}: client {who} gone ({why}); waiting for the next one")

    def _accept(self) -> None:
        listen = self._listen
        if listen is None:
            raise TransportError(f"{self.url}: not open")
        while True:
            try:
                conn, addr = listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self._client is not None:
                conn.close()
                self.counters["connections_refused"] += 1
                continue
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._client = conn
            self.client_address = addr
            self.counters["connects"] += 1
            self._attach(conn.fileno())
            self._say(f"{self.url}: client {addr[0]}:{addr[1]} connected")

    def receive(self) -> list:
        if self._poller is None:
            raise TransportError(f"{self.url}: not open")
        self._accept()
        out: list = []
        if self._fd is not None:
            self._flush()
            self._read(out)
        return out

    @property
    def local_address(self) -> tuple[str, int]:
        if self._listen is None:
            raise TransportError(f"{self.url}: not open")
        return self._listen.getsockname()


class SerialTransport(_StreamTransport):
    """``serial:DEVICE:BAUD``: a serial port through pyserial, read and written non-blocking."""

    _empty_read_is_eof = False

    def __init__(self, url, notify=None, clock=time.monotonic, low_priority_ids=(), high_water: int | None = None):
        if high_water is None:          # 20 ms of the line (10 bits a byte), at least 512 bytes
            high_water = max(512, int(url.baud / 10 * 0.02))
        super().__init__(url, notify, clock, low_priority_ids, high_water)
        self._ser: Any = None            # serial.Serial (pyserial has no type hints)
        self._retry_at = 0.0

    def _open_port(self):
        try:
            import serial
        except ImportError:   # pragma: no cover - a dependency of the package
            raise TransportError(errno.ENOENT, "serial links need pyserial (pip install pyserial)") from None
        u = self.url
        try:
            ser = serial.Serial(port=u.device, baudrate=u.baud, timeout=0, write_timeout=0,
                                rtscts=u.flow_control, exclusive=True)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise TransportError(errno.EIO, f"cannot open {u}: {exc}") from None
        os.set_blocking(ser.fileno(), False)
        return ser

    def open(self) -> SerialTransport:
        if self._poller is not None:
            return self
        ser = self._open_port()
        self._poller = _Poller()
        self._ser = ser
        self.counters["connects"] += 1
        self._attach(ser.fileno())
        return self

    def close(self) -> None:
        if self._ser is not None:
            self._detach()
            try:
                self._ser.close()
            except Exception:
                pass
            self._ser = None
        if self._poller is not None:
            self._poller.close()
            self._poller = None

    def _lost(self, why: str) -> None:
        self._detach()
        try:
            self._ser.close()
        except Exception:
            pass
        self._ser = None
        self.counters["disconnects"] += 1
        self._retry_at = self.clock() + SERIAL_REOPEN_S
        self._say(f"{self.url}: port failed ({why}); reopening every {SERIAL_REOPEN_S:g} s")

    def receive(self) -> list:
        if self._poller is None:
            raise TransportError(f"{self.url}: not open")
        if self._ser is None and self.clock() >= self._retry_at:
            try:
                self._ser = self._open_port()
            except TransportError:
                self.counters["connect_failures"] += 1
                self._retry_at = self.clock() + SERIAL_REOPEN_S
            else:
                self.counters["connects"] += 1
                self._attach(self._ser.fileno())
                self._say(f"{self.url}: reopened")
        out: list = []
        if self._fd is not None:
            self._flush()
            self._read(out)
        return out

    @property
    def local_address(self) -> tuple[str, int]:
        return (self.url.device, 0)


def open_transport(url: ConnectionURL, *, notify=None, clock=time.monotonic, low_priority_ids=(),
                   accept_source=None) -> Transport:
    """The (unopened) transport of ``url``."""
    if url.kind in ("udpin", "udpout"):
        return UdpTransport(url, notify, clock, accept_source=accept_source)
    if url.kind == "tcp":
        return TcpClientTransport(url, notify, clock, low_priority_ids)
    if url.kind == "tcpin":
        return TcpServerTransport(url, notify, clock, low_priority_ids)
    if url.kind == "serial":
        return SerialTransport(url, notify, clock, low_priority_ids)
    raise TransportError(errno.EINVAL, f"no transport for {url}")
