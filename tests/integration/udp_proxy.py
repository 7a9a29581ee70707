"""A loopback UDP proxy that corrupts chosen MAVLink messages on their way, for tests.

    bridge --(udpout)--> [proxy.port]  proxy  [ephemeral] --> daemon (udpin:127.0.0.1:TARGET)
    bridge <------------ [proxy.port]  proxy  [ephemeral] <-- daemon (answers whoever spoke)

Every datagram from the upstream side (the autopilot) is forwarded to ``target_port``;
every datagram from the target goes back to the last upstream address. While faults
are enabled (:meth:`UdpFaultProxy.enable`), each upstream datagram carrying one of the
``msg_ids`` may be, with the given probabilities (seeded ``np.random.default_rng``):

* ``dup``: forwarded twice;
* ``reorder``: held back and forwarded right after the next datagram of the same kind;
* ``drop``: not forwarded;
* ``garble``: forwarded with one byte of its payload or CRC XOR-ed with a non-zero
  value (a CRC-16 catches every single-byte error, so the receiver must refuse it).

After a fault the next ``cooldown`` targeted datagrams pass untouched, so faults never
overlap (a reordered message is released by a clean one). Everything is counted in
:attr:`UdpFaultProxy.counts`, and the ``time_usec`` (the first 8 payload bytes, as
in ODOMETRY) of each targeted datagram is recorded: :attr:`forwarded_t_us` lists the
intact ones in the order they were forwarded (a duplicate twice), :attr:`faults` lists
``(kind, time_usec)`` of each fault.

A loss *burst* (``burst`` probability) drops ``burst_len`` targeted datagrams in a row.

The other direction (companion -> autopilot: setpoints, commands) has the same faults,
with their own probabilities and message ids (``up_p``, ``up_msg_ids``, default
SET_ACTUATOR_CONTROL_TARGET 139), counted in :attr:`up_counts`. Each direction can also be
delayed by a fixed ``delay_s`` plus a seeded uniform ``jitter_s`` (datagrams keep their
order: a delayed datagram never overtakes an earlier one, as on a serial or in-order link).

The proxy runs in one thread that :meth:`stop` ends (select with a 50 ms timeout, less
while delayed datagrams wait); sockets are bound to 127.0.0.1 on free ports. Nothing is
opened in the constructor.
"""

from __future__ import annotations

import heapq
import select
import socket
import threading
import time

import numpy as np

__all__ = ["UdpFaultProxy", "mavlink_msgid", "FAULT_KINDS"]

FAULT_KINDS = ("dup", "reorder", "drop", "garble", "burst")
_MAX_DATAGRAM = 65535


def mavlink_msgid(data: bytes) -> int | None:
    """Message id of a MAVLink 1 or 2 packet at the start of ``data`` (None if neither)."""
    if len(data) >= 10 and data[0] == 0xFD:
        return data[7] | (data[8] << 8) | (data[9] << 16)
    if len(data) >= 6 and data[0] == 0xFE:
        return data[5]
    return None


def _time_usec(data: bytes) -> int:
    """First 8 payload bytes of a MAVLink 2 packet as little-endian uint64 (zero-padded)."""
    payload = data[10:10 + data[1]]
    return int.from_bytes(bytes(payload[:8]).ljust(8, b"\x00"), "little")


class UdpFaultProxy:
    """Forward UDP datagrams between an autopilot and a companion, corrupting some.

    Args:
        target_port: the companion's port on 127.0.0.1.
        seed: seed of the fault generator.
        p: probability of each fault kind per targeted datagram, e.g.
            ``{"dup": 0.01, "reorder": 0.01, "drop": 0.01, "garble": 0.01}`` (sum <= 1).
        msg_ids: MAVLink message ids that may be corrupted (default ODOMETRY, 331).
        cooldown: clean targeted datagrams after each fault.

    Attributes:
        port: the upstream port (point the autopilot's link there), after :meth:`open`.
        counts: ``targeted`` (datagrams of ``msg_ids`` seen), ``in_window`` (seen while
            enabled), one count per fault kind, ``up`` / ``down`` (datagrams forwarded
            each way), ``down_no_peer`` (target spoke before the autopilot).
        forwarded_t_us: ``time_usec`` of every intact targeted datagram forwarded, in order.
        faults: ``(kind, time_usec)`` of every fault injected, in order.
    """

    def __init__(self, target_port: int, seed: int, p: dict, msg_ids=(331,), cooldown: int = 3, *,
                 burst_len: int = 25, delay_s: float = 0.0, jitter_s: float = 0.0,
                 up_p: dict | None = None, up_msg_ids=(139,), up_delay_s: float = 0.0,
                 up_jitter_s: float = 0.0):
        for probs in (p, up_p or {}):
            unknown = set(probs) - set(FAULT_KINDS)
            if unknown or sum(probs.values()) > 1.0 or min(probs.values(), default=0.0) < 0.0:
                raise ValueError(f"fault probabilities {probs!r}: kinds {FAULT_KINDS}, each >= 0, sum <= 1")
        self.target = ("127.0.0.1", int(target_port))
        self.p = {k: float(p.get(k, 0.0)) for k in FAULT_KINDS}
        self.msg_ids = frozenset(int(m) for m in msg_ids)
        self.cooldown = int(cooldown)
        self.burst_len = int(burst_len)
        self.delay_s, self.jitter_s = float(delay_s), float(jitter_s)
        self.up_p = {k: float((up_p or {}).get(k, 0.0)) for k in FAULT_KINDS}
        self.up_msg_ids = frozenset(int(m) for m in up_msg_ids)
        self.up_delay_s, self.up_jitter_s = float(up_delay_s), float(up_jitter_s)
        self.up_counts = {"targeted": 0, "in_window": 0, **{k: 0 for k in FAULT_KINDS}}
        self._up_held: bytes | None = None
        self._up_calm = 0
        self._up_burst = 0
        self._burst = 0
        self._queue: list = []           # (release time, n, socket, data, address)
        self._n_queued = 0
        self._last_release = {"down": 0.0, "up": 0.0}
        self._rng = np.random.default_rng(seed)
        self._up_rng = np.random.default_rng([seed, 1])
        self._delay_rng = np.random.default_rng([seed, 2])
        self.port = 0
        self.counts = {"targeted": 0, "in_window": 0, "up": 0, "down": 0, "down_no_peer": 0,
                       **{k: 0 for k in FAULT_KINDS}}
        self.forwarded_t_us: list[int] = []
        self.faults: list[tuple[str, int]] = []
        self._up_sock: socket.socket | None = None     # open() binds it, stop() closes it
        self._down_sock: socket.socket | None = None
        self._upstream_addr: tuple[str, int] | None = None
        self._held: bytes | None = None
        self._calm = 0
        self._window = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> UdpFaultProxy:
        """Bind both sockets on 127.0.0.1 (free ports)."""
        self._up_sock = up_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        up_sock.bind(("127.0.0.1", 0))
        self._down_sock = down_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        down_sock.bind(("127.0.0.1", 0))
        for s in (up_sock, down_sock):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.setblocking(False)
        self.port = up_sock.getsockname()[1]
        return self

    def start(self) -> UdpFaultProxy:
        """Open (if needed) and start the forwarding thread."""
        if self._up_sock is None:
            self.open()
        self._thread = threading.Thread(target=self._run, name="udp-fault-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread (joined within ``timeout``) and close the sockets."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RuntimeError("udp fault proxy thread did not stop")
            self._thread = None
        for s in (self._up_sock, self._down_sock):
            if s is not None:
                s.close()
        self._up_sock = self._down_sock = None

    def __enter__(self) -> UdpFaultProxy:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def enable(self, n_targeted: int) -> None:
        """Inject faults into the next ``n_targeted`` targeted datagrams."""
        with self._lock:
            self._window = int(n_targeted)

    @property
    def window_left(self) -> int:
        """Targeted datagrams left in the fault window."""
        with self._lock:
            return self._window

    # ------------------------------------------------------------------ forwarding
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                timeout = 0.05
                if self._queue:
                    timeout = min(timeout, max(0.0, self._queue[0][0] - time.monotonic()))
                up_sock, down_sock = self._up_sock, self._down_sock
                # start() opened both; stop() clears them only after this thread ended
                assert up_sock is not None and down_sock is not None
                r, _, _ = select.select([up_sock, down_sock], [], [], timeout)
                if up_sock in r:
                    self._drain_up()
                if down_sock in r:
                    self._drain_down()
                self._release(time.monotonic())
        except BaseException as exc:  # reported to the test by stop()/error
            self.error = exc

    def _transmit(self, direction: str, sock, data: bytes, addr) -> bool:
        """Send now, or queue for the direction's delay plus jitter (order kept)."""
        delay, jitter = ((self.delay_s, self.jitter_s) if direction == "down"
                         else (self.up_delay_s, self.up_jitter_s))
        if delay <= 0.0 and jitter <= 0.0 and not self._queue:
            return self._sendto(sock, data, addr)
        t = time.monotonic() + delay + (jitter * float(self._delay_rng.random()) if jitter > 0 else 0.0)
        t = max(t, self._last_release[direction])
        self._last_release[direction] = t
        self._n_queued += 1
        heapq.heappush(self._queue, (t, self._n_queued, sock, data, addr))
        return True

    def _release(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, sock, data, addr = heapq.heappop(self._queue)
            self._sendto(sock, data, addr)

    @staticmethod
    def _sendto(sock, data: bytes, addr) -> bool:
        try:
            sock.sendto(data, addr)
            return True
        except ConnectionRefusedError:   # the receiver is not bound (yet, or any more)
            return False

    def _drain_up(self) -> None:
        sock = self._up_sock
        assert sock is not None  # called by _run only, while the sockets are open
        while True:
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue
            self._upstream_addr = addr
            if mavlink_msgid(data) in self.msg_ids:
                self._targeted(data)
            else:
                self._send_down(data)

    def _drain_down(self) -> None:
        sock = self._down_sock
        assert sock is not None  # called by _run only, while the sockets are open
        while True:
            try:
                data, _ = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue
            if self._upstream_addr is None:
                self.counts["down_no_peer"] += 1
                continue
            if mavlink_msgid(data) in self.up_msg_ids:
                self._targeted_up(data)
            else:
                self._send_up(data)

    def _send_up(self, data: bytes) -> None:
        if self._transmit("up", self._up_sock, data, self._upstream_addr):
            self.counts["up"] += 1

    def _send_down(self, data: bytes) -> None:
        if self._transmit("down", self._down_sock, data, self.target):
            self.counts["down"] += 1

    def _forward_intact(self, data: bytes) -> None:
        self._send_down(data)
        self.forwarded_t_us.append(_time_usec(data))

    def _targeted(self, data: bytes) -> None:
        self.counts["targeted"] += 1
        kind = None
        with self._lock:
            active = self._window > 0
            if active:
                self._window -= 1
        if active:
            self.counts["in_window"] += 1
            # one draw per targeted datagram in the window, whatever happens, so the
            # fault sequence depends on the seed only
            u = self._rng.random()
            if self._calm > 0:
                self._calm -= 1
            else:
                acc = 0.0
                for k in FAULT_KINDS:
                    acc += self.p[k]
                    if u < acc:
                        kind = k
                        break
        if self._burst > 0:   # inside a loss burst
            self._burst -= 1
            self.faults.append(("burst", _time_usec(data)))
            return
        if self._held is not None:  # release a reordered datagram after this one
            held, self._held = self._held, None
            self._forward_intact(data)
            self._forward_intact(held)
            return
        if kind is None:
            self._forward_intact(data)
            return
        self.counts[kind] += 1
        self.faults.append((kind, _time_usec(data)))
        self._calm = self.cooldown
        if kind == "burst":
            self._burst = self.burst_len - 1
            self._calm = self.cooldown + self.burst_len
        elif kind == "dup":
            self._forward_intact(data)
            self._forward_intact(data)
        elif kind == "reorder":
            self._held = data
        elif kind == "garble":
            b = bytearray(data)
            i = int(self._rng.integers(10, len(b)))  # payload or CRC, never the header
            b[i] ^= int(self._rng.integers(1, 256))
            self._send_down(bytes(b))
        # "drop": nothing

    def _targeted_up(self, data: bytes) -> None:
        """The same faults on the companion's setpoints (no fault window: always on)."""
        n = self.up_counts
        n["targeted"] += 1
        n["in_window"] += 1
        u = self._up_rng.random()
        kind = None
        if self._up_burst > 0:
            self._up_burst -= 1
            return
        if self._up_calm > 0:
            self._up_calm -= 1
        else:
            acc = 0.0
            for k in FAULT_KINDS:
                acc += self.up_p[k]
                if u < acc:
                    kind = k
                    break
        if self._up_held is not None:
            held, self._up_held = self._up_held, None
            self._send_up(data)
            self._send_up(held)
            return
        if kind is None:
            self._send_up(data)
            return
        n[kind] += 1
        self._up_calm = self.cooldown
        if kind == "burst":
            self._up_burst = self.burst_len - 1
            self._up_calm = self.cooldown + self.burst_len
        elif kind == "dup":
            self._send_up(data)
            self._send_up(data)
        elif kind == "reorder":
            self._up_held = data
        elif kind == "garble":
            b = bytearray(data)
            i = int(self._up_rng.integers(10, len(b)))
            b[i] ^= int(self._up_rng.integers(1, 256))
            self._send_up(bytes(b))
