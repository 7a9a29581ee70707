"""Issue 17 end to end: whole lockstep missions over serial and TCP, and every attack replayed.

Each test flies the figure-8 mission (daemon and sim-bridge as subprocesses, lockstep, free
ports) and checks the outcome of the flight, not speed: the mission completes (exit 0),
its trajectory RMSE is within 10 % of a clean UDP flight of the same mission (lockstep:
the same setpoints give the same flight), and every packet the attack sent is accounted
for in the counters. The attacks are those of the issue: one spoofed HEARTBEAT 1/1
AUTO.LOITER to the daemon's port; datagrams trying to redirect the daemon's peer; zero
setpoints and a forced disarm (21196) from system 42; a HEARTBEAT flood of ~100 k packets/s
on the bridge's API link; PARAM_REQUEST_LIST floods on the GCS and API links; with signing
required: unsigned setpoints, a spoofed forced disarm and replayed signed packets.
Floods are bounded (a fixed packet count, a wall-time cap); their rate is what the machine
allows, and no assertion depends on it.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sanm_companion.mavlink import codec  # noqa: E402
from tests.integration.harness import Loopback, read_tlog  # noqa: E402

pytestmark = pytest.mark.integration

FLY = ["--lockstep"]
FLOODER = str(Path(__file__).with_name("flooder.py"))
# a flooder takes a core of a 2-core machine: the bridge waits longer before free-running
FLOOD_BRIDGE = ["--lockstep-timeout", "2"]


def _rmse(summary) -> float:
    return summary["phases"]["trajectory"]["rmse_pos_m"]


def _summary(lb) -> dict:
    return json.loads(lb.summary_json.read_text())


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The clean UDP flight: its summary (RMSE reference)."""
    lb = Loopback(tmp_path_factory.mktemp("clean"), fly_args=FLY)
    try:
        lb.start()
        code = lb.wait_daemon(180.0)
        assert code == 0, "\n".join(lb.lines[-30:])
        assert lb.stop_bridge() == 0
        return _summary(lb)
    finally:
        lb.close()


def _close_to(summary, clean, tol=0.10):
    r, c = _rmse(summary), _rmse(clean)
    assert math.isfinite(r) and abs(r / c - 1.0) <= tol, (r, c)


def _attacker(sysid=1, compid=1):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)   # a peer of the link gets its telemetry too
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s, mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def _drain(sock) -> list:
    p = mavlink.MAVLink(None)
    out: list = []
    while True:
        try:
            data = sock.recv(65535)
        except (BlockingIOError, InterruptedError):
            return out
        out += p.parse_buffer(data) or []


def _flood(to, kind, count, rate=100_000, **kw):
    args = [sys.executable, FLOODER, "--to", f"{to[0]}:{to[1]}", "--kind", kind, "--rate", str(rate),
            "--count", str(count), "--max-s", "30"]
    for k, v in kw.items():
        args += [f"--{k}", str(v)]
    return subprocess.Popen(args, stdout=subprocess.PIPE, text=True)


def _flood_result(proc, lb) -> dict:
    end = time.monotonic() + 60.0
    while proc.poll() is None and time.monotonic() < end:
        lb._read(0.05)                           # keep reading the daemon meanwhile
    if proc.poll() is None:
        proc.kill()
        proc.wait(5)
        raise AssertionError("the flooder did not finish in 60 s")
    return json.loads(proc.stdout.read())


def _shared(stats, link) -> int:
    """Datagrams the bridge read on a link's shared socket (not from a pinned controller)."""
    return stats[f"{link}.rx_datagrams"] - stats[f"{link}.rx_pinned"]


# --------------------------------------------------------------------------- transports
@pytest.mark.parametrize("link", ["serial", "tcp"])
def test_a_whole_sitl_flight_over(link, tmp_path, clean):
    from sanm_companion.app.sitl import launch

    r = launch("figure8_wind", tmp_path, link=link, timeout_s=240.0, echo=lambda s: None)
    assert r["daemon_code"] == 0 and r["bridge_code"] == 0, r
    s = r["summary"]
    _close_to(s, clean, tol=0.02)
    c = s["link"]
    assert c["connects"] == 1 and c["rx_bad"] == 0 and c["rx_messages"] > 10000
    assert s["phases"]["trajectory"]["n_samples"] == clean["phases"]["trajectory"]["n_samples"]


# --------------------------------------------------------------------------- the daemon's port
def test_a_spoofed_heartbeat_to_the_daemon_does_not_end_the_mission(tmp_path, clean):
    with Loopback(tmp_path, fly_args=FLY) as lb:
        lb.start()
        lb.wait_for("phase: trajectory", 120.0)
        sock, mav = _attacker(1, 1)
        loiter = bytes(mav.heartbeat_encode(2, 12, 1 | 128, codec.px4_custom_mode(4, 3), 4).pack(mav))
        try:
            sock.sendto(loiter, ("127.0.0.1", lb.api_port))          # one spoofed HEARTBEAT
            n = 1
            for _ in range(20):                                     # and more through the trajectory
                lb._read(0.1)
                sock.sendto(loiter, ("127.0.0.1", lb.api_port))
                n += 1
            code = lb.wait_daemon(180.0)
            assert code == 0, "\n".join(lb.lines[-30:])
            assert _drain(sock) == []                               # the daemon never answered it
        finally:
            sock.close()
        assert lb.stop_bridge() == 0
        s = _summary(lb)
        _close_to(s, clean)
        assert s["link"]["rx_other_address"] == n and s["link"]["peer_moves"] == 0


def test_datagrams_from_elsewhere_do_not_redirect_the_daemon(tmp_path, clean):
    with Loopback(tmp_path, fly_args=FLY) as lb:
        lb.start()
        lb.wait_for("phase: trajectory", 120.0)
        sock, mav = _attacker(1, 1)
        nan21 = [math.nan] * 21
        odo = bytes(mav.odometry_encode(10 ** 9, 1, 12, 50.0, 50.0, -50.0, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                        nan21, nan21, 0, 0, 100).pack(mav))
        others = [odo, bytes(mav.command_ack_encode(400, 0, 0, 0, 1, 191).pack(mav)),
                  bytes(mav.statustext_encode(2, b"Failsafe activated", 0, 0).pack(mav)), b"\xfd\x01junk",
                  bytes(mav.heartbeat_encode(2, 12, 1, codec.px4_custom_mode(4, 6), 4).pack(mav))]
        n = 0
        try:
            for _k in range(40):
                for d in others:
                    sock.sendto(d, ("127.0.0.1", lb.api_port))
                    n += 1
                lb._read(0.05)
            code = lb.wait_daemon(180.0)
            assert code == 0, "\n".join(lb.lines[-30:])
            assert _drain(sock) == []
        finally:
            sock.close()
        assert lb.stop_bridge() == 0
        s = _summary(lb)
        _close_to(s, clean)
        assert s["link"]["rx_other_address"] == n


# --------------------------------------------------------------------------- system 42
def _system_42_attack(lb, ports):
    """125 zero setpoints and a forced disarm to the API link, a forced disarm to the GCS link."""
    sock, mav = _attacker(42, 1)
    got = []
    try:
        for k in range(125):
            sock.sendto(bytes(mav.set_actuator_control_target_encode(k, 0, 1, 1, [0.0] * 8).pack(mav)), ports["api"])
            got += _drain(sock)
            if k % 25 == 0:
                lb._read(0.02)
        disarm = bytes(mav.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(mav))
        sock.sendto(disarm, ports["api"])
        sock.sendto(disarm, ports["gcs"])
        end = time.monotonic() + 5.0                   # the two ACKs, if the bridge answers
        while sum(m.get_type() == "COMMAND_ACK" for m in got) < 2 and time.monotonic() < end:
            lb._read(0.05)
            got += _drain(sock)
        return got
    finally:
        sock.close()


def test_system_42_cannot_steer_a_bridge_that_allows_only_the_companion(tmp_path, clean):
    with Loopback(tmp_path, fly_args=FLY, bridge_args=["--allow-control", "1"], bridge_quiet=False) as lb:
        lb.start()
        ports = lb.bridge_local_ports()
        lb.wait_for("phase: trajectory", 120.0)
        answers = _system_42_attack(lb, ports)
        code = lb.wait_daemon(180.0)
        assert code == 0, "\n".join(lb.lines[-30:])
        assert lb.stop_bridge() == 0
        st = lb.bridge_stats()
        _close_to(_summary(lb), clean)
        assert st["setpoints_refused_not_allowed"] == 125 and st["commands_refused_not_allowed"] == 2
        acks = [m for m in answers if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 2 and all(a.result == mavlink.MAV_RESULT_DENIED for a in acks)
        assert any("not an allowed controller: 42/1" in ln for ln in lb.lines)   # the one STATUSTEXT


def test_without_an_allow_list_system_42_steers_as_it_would_on_px4(tmp_path):
    """The default is PX4's (any system); the same attack then does take the vehicle."""
    with Loopback(tmp_path, fly_args=FLY, bridge_quiet=False) as lb:
        lb.start()
        ports = lb.bridge_local_ports()
        lb.wait_for("phase: trajectory", 120.0)
        _system_42_attack(lb, ports)
        code = lb.wait_daemon(180.0)
        assert code == 6, "\n".join(lb.lines[-30:])         # disarmed in the air: taken over
        lb.stop_bridge()


# --------------------------------------------------------------------------- floods
def test_a_heartbeat_flood_on_the_bridges_api_link(tmp_path, clean):
    with Loopback(tmp_path, fly_args=FLY, bridge_args=FLOOD_BRIDGE, bridge_quiet=False) as lb:
        lb.start()
        ports = lb.bridge_local_ports()
        lb.wait_for("phase: trajectory", 120.0)
        fl = _flood(ports["api"], "heartbeat", 300_000)
        sent = _flood_result(fl, lb)["sent"]
        code = lb.wait_daemon(240.0)
        assert code == 0, "\n".join(lb.lines[-30:])
        assert lb.stop_bridge() == 0
        st = lb.bridge_stats()
        _close_to(_summary(lb), clean)
        assert st["api.rx_pinned"] > 5000                  # the companion had its own queue
        # every flood datagram was read (and handled or limited) or dropped by the kernel,
        # counted; the few more are the companion's first datagrams, before it was pinned
        accounted = _shared(st, "api") + st["api.rx_kernel_dropped"]
        assert sent <= accounted <= sent + 10, (sent, st)


def test_parameter_list_floods_on_the_gcs_and_api_links(tmp_path, clean):
    with Loopback(tmp_path, fly_args=FLY, bridge_args=FLOOD_BRIDGE, bridge_quiet=False) as lb:
        lb.start()
        ports = lb.bridge_local_ports()
        lb.wait_for("phase: trajectory", 120.0)
        fg = _flood(ports["gcs"], "param_request_list", 150_000, rate=50_000, sysid=255)
        fa = _flood(ports["api"], "param_request_list", 150_000, rate=50_000, sysid=254)
        sent_g = _flood_result(fg, lb)["sent"]
        sent_a = _flood_result(fa, lb)["sent"]
        code = lb.wait_daemon(240.0)
        assert code == 0, "\n".join(lb.lines[-30:])
        assert lb.stop_bridge() == 0
        st = lb.bridge_stats()
        _close_to(_summary(lb), clean)
        for link, sent in (("gcs", sent_g), ("api", sent_a)):
            accounted = _shared(st, link) + st[f"{link}.rx_kernel_dropped"]
            assert sent <= accounted <= sent + 10, (link, sent, st)
        handled = st["param_lists_answered"] + st["param_lists_limited"]
        read = sum(_shared(st, k) - st[f"{k}.rx_source_limited"] for k in ("api", "gcs"))
        assert read - 10 <= handled <= read
        assert st["param_lists_answered"] <= 2 * 60        # at most one a second per requester
        # the lists went to the requesters only: the daemon never got a PARAM_VALUE
        assert not any(m.get_type() == "PARAM_VALUE" for m in read_tlog(lb.tlog))


# --------------------------------------------------------------------------- signing
def _key(tmp_path) -> Path:
    p = tmp_path / "signing.key"
    p.write_text(os.urandom(32).hex() + "\n")
    os.chmod(p, 0o600)
    return p


def test_signed_flight_refuses_unsigned_spoofed_and_replayed_packets(tmp_path, clean):
    key = _key(tmp_path)
    with Loopback(tmp_path, fly_args=FLY, signing_key=key, bridge_quiet=False) as lb:
        lb.start()
        ports = lb.bridge_local_ports()
        lb.wait_for("phase: trajectory", 120.0)
        sock, mav = _attacker(1, 191)                 # claims to be the companion
        try:
            for k in range(125):
                sock.sendto(bytes(mav.set_actuator_control_target_encode(k, 0, 1, 1, [0.0] * 8).pack(mav)),
                            ports["api"])
            sock.sendto(bytes(mav.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(mav)),
                        ports["api"])
            # replay what the companion itself signed and sent: its neutral setpoints and commands
            sent = [m for m in read_tlog(lb.tlog) if m.get_srcComponent() == 191
                    and m.get_type() in ("SET_ACTUATOR_CONTROL_TARGET", "COMMAND_LONG")]
            replays = [bytes(m.get_msgbuf()) for m in sent[:200]]
            assert len(replays) == 200 and all(r[2] & 1 for r in replays)
            for r in replays:
                sock.sendto(r, ports["api"])
            lb._read(0.2)
        finally:
            sock.close()
        code = lb.wait_daemon(180.0)
        assert code == 0, "\n".join(lb.lines[-30:])
        assert lb.stop_bridge() == 0
        st = lb.bridge_stats()
        s = _summary(lb)
        _close_to(s, clean)
        assert st["setpoints_refused_unsigned"] == 125 and st["commands_refused_unsigned"] == 1
        assert st["api.rx_replayed"] == 200 and st["api.rx_bad_signature"] == 0
        assert any("signing required: setpoint from 1/191 refused" in ln for ln in lb.lines)
        assert s["link"]["rx_unsigned"] == 0 and s["link"]["rx_messages"] > 10000
        msgs = read_tlog(lb.tlog)
        assert msgs and all(m.get_msgbuf()[2] & 1 for m in msgs)        # everything signed both ways


# --------------------------------------------------------------------------- a TCP drop in flight
class _DroppingProxy:
    """A TCP relay daemon <-> bridge that can drop the daemon's side once (a thread, stopped
    by :meth:`close`). The bridge's side stays connected, as a telemetry radio's would."""

    def __init__(self, upstream):
        import threading

        self.upstream = upstream
        self.listen = socket.socket()
        self.listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listen.bind(("127.0.0.1", 0))
        self.listen.listen(2)
        self.port = self.listen.getsockname()[1]
        self.down = self.up = None
        self.accepted = 0
        self._drop = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def drop(self):
        self._drop.set()

    def _run(self):
        while not self._stop.is_set():
            socks = [self.listen] + [s for s in (self.down, self.up) if s is not None]
            r, _, _ = select.select(socks, [], [], 0.05)
            if self._drop.is_set() and self.down is not None:
                self._drop.clear()
                self.down.close()
                self.down = None
                continue
            for s in r:
                if s is self.listen:
                    conn, _ = self.listen.accept()
                    if self.down is not None:
                        conn.close()
                        continue
                    if self.up is None:
                        try:
                            self.up = socket.create_connection(self.upstream, timeout=5)
                        except OSError:          # the bridge is not listening yet: try again later
                            conn.close()
                            continue
                    for c in (conn, self.up):        # no Nagle delay on a relay of small packets
                        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self.down = conn
                    self.accepted += 1
                    continue
                try:
                    data = s.recv(65536)
                    other = self.up if s is self.down else self.down
                    if data and other is not None:
                        other.sendall(data)
                except OSError:                      # a side reset at the end of the run
                    data = b""
                if not data:
                    return

    def close(self):
        self._stop.set()
        self._thread.join(5)
        for s in (self.listen, self.down, self.up):
            if s is not None:
                s.close()


def test_a_tcp_link_dropped_in_flight_reconnects_and_the_mission_completes(tmp_path, clean):
    from sanm_companion.app.sitl import free_tcp_port

    bridge_port = free_tcp_port()
    proxy = _DroppingProxy(("127.0.0.1", bridge_port))
    try:
        lb = Loopback(tmp_path, fly_args=FLY + ["--connect", f"tcp:127.0.0.1:{proxy.port}"],
                      bridge_args=FLOOD_BRIDGE + ["--api-url", f"tcpin:127.0.0.1:{bridge_port}"])
        with lb:
            lb.start()
            lb.wait_for("phase: trajectory", 120.0)
            n = len(lb.lines)
            proxy.drop()
            end = time.monotonic() + 30.0
            while not any("reconnected" in ln for ln in lb.lines[n:]) and time.monotonic() < end:
                lb._read(0.05)
            assert any("connection lost" in ln for ln in lb.lines[n:]), "\n".join(lb.lines[-20:])
            code = lb.wait_daemon(180.0)
            assert code == 0, "\n".join(lb.lines[-30:])
            assert lb.stop_bridge() == 0
            s = _summary(lb)
            _close_to(s, clean)
            c = s["link"]
            assert proxy.accepted == 2                       # connected, dropped, connected again
            # (the connections the proxy closed before the bridge was up count as well)
            assert c["connects"] >= 2 and c["disconnects"] == c["connects"] - 1
    finally:
        proxy.close()
