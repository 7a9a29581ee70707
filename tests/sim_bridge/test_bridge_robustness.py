"""Malformed input while flying, and lockstep determinism, against a sim-bridge process.

* 10 000 random, truncated, corrupted, unknown-id and other-system datagrams into each
  link while the vehicle hovers in HOLD: it keeps flying, HEARTBEAT and ODOMETRY keep
  coming, every drop counter rises, the process stops cleanly.
* Bad setpoints in OFFBOARD: NaN refused and counted, out-of-range clamped and counted,
  group 1 and other systems ignored.
* Lockstep: one control period per setpoint, ODOMETRY right after it, and two runs
  with the same setpoints give bit-identical states.
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from tests.sim_bridge.test_bridge_pymavlink import (
    PX4_HOLD,
    PX4_OFFBOARD,
    BridgeProcess,
    Seen,
    client,
    command,
    mavlink,
    pump,
    wait_heartbeat,
)

pytestmark = pytest.mark.integration


def _junk(rng: np.random.Generator, mav, n: int) -> list[bytes]:
    """n datagrams: random bytes, truncated / bit-flipped valid packets, unknown ids, another system."""
    valid = [
        mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav),
        mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav),
        mav.set_actuator_control_target_encode(0, 0, 1, 1, [1.0] * 8).pack(mav),
        mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 30.0, 9).pack(mav),
    ]
    out = []
    for k in range(n):
        kind = k % 6
        if kind == 0:
            out.append(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        elif kind == 1:                     # valid packet cut short
            p = valid[int(rng.integers(len(valid)))]
            out.append(p[:int(rng.integers(1, len(p)))])
        elif kind == 2:                     # one byte changed after the header: CRC error
            p = bytearray(valid[int(rng.integers(len(valid)))])
            i = int(rng.integers(10, len(p)))
            p[i] ^= int(rng.integers(1, 256))
            out.append(bytes(p))
        elif kind == 3:                     # well-formed v2 frame of an id no dialect has
            payload = rng.integers(0, 256, 20, dtype=np.uint8).tobytes()
            msgid = 0xABCDE
            hdr = bytes([0xFD, len(payload), 0, 0, k & 0xFF, 250, 1, msgid & 0xFF, (msgid >> 8) & 0xFF,
                         msgid >> 16])
            out.append(hdr + payload + b"\x00\x00")
        elif kind == 4:                     # valid, but for system 9
            out.append(mav.command_long_encode(9, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0).pack(mav))
        else:                               # MAVLink start byte with a random header
            out.append(b"\xfd" + rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes())
    return out


def _answered(sock: socket.socket, ask: bytes, links: tuple, keep_flying, timeout_s: float = 20.0) -> bool:
    """Send ``ask`` (a PARAM_REQUEST_READ) from ``sock`` to each address in ``links`` and wait
    until a PARAM_VALUE came back from each (resent every 2 s); ``keep_flying`` is called
    between reads so the test client keeps sending setpoints."""
    parsers = {a: mavlink.MAVLink(None) for a in links}
    waiting = set(links)
    t_end = time.monotonic() + timeout_s
    t_resend = 0.0
    while waiting and time.monotonic() < t_end:
        if time.monotonic() >= t_resend:
            for a in waiting:
                sock.sendto(ask, a)
            t_resend = time.monotonic() + 2.0
        keep_flying()
        try:
            data, src = sock.recvfrom(65536)
        except TimeoutError:
            continue
        if src in parsers:
            parsers[src].robust_parsing = True
            for m in parsers[src].parse_buffer(data) or []:
                if m.get_type() == "PARAM_VALUE":
                    waiting.discard(src)
    return not waiting


def test_malformed_datagrams_while_flying_and_bad_setpoints():
    api, api_port = client()
    gcs, gcs_port = client(source_system=254)
    bridge = BridgeProcess("--api-url", f"udpout:127.0.0.1:{api_port}", "--gcs-url", f"udpout:127.0.0.1:{gcs_port}")
    seen, seen_gcs = Seen(), Seen()
    try:
        wait_heartbeat(api, seen)
        assert pump(gcs, seen_gcs, 10.0, until=lambda s: s.heartbeat is not None)
        api_addr, gcs_addr = next(iter(api.clients)), next(iter(gcs.clients))   # the bridge sockets
        assert command(api, seen, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        pump(api, seen, 1.2, setpoint=[0.0] * 8)
        assert command(api, seen, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0, setpoint=[0.0] * 8) == 0
        up = [0.78] * 4 + [0.0] * 4
        pump(api, seen, 1.0, setpoint=up)

        # bad setpoints in OFFBOARD, interleaved with good ones
        hover = [0.7214] * 4 + [0.0] * 4
        for _k in range(20):
            api.mav.set_actuator_control_target_send(0, 0, 1, 1, [math.nan] + [0.7] * 7)
            api.mav.set_actuator_control_target_send(0, 0, 1, 1, [math.inf, 0.7, 0.7, 0.7, 0, 0, 0, 0])
            api.mav.set_actuator_control_target_send(0, 1, 1, 1, [0.0] * 8)            # group 1
            api.mav.set_actuator_control_target_send(0, 0, 9, 1, [0.0] * 8)            # system 9
            api.mav.set_actuator_control_target_send(0, 0, 1, 1, [0.7214, 0.7214, 0.7214, 0.7214,
                                                                 math.nan, 0, 0, 0])    # unused NaN ok
            pump(api, seen, 0.02, setpoint=hover)
        api.mav.set_actuator_control_target_send(0, 0, 1, 1, [1.5, -0.5, 0.7, 0.7, 0, 0, 0, 0])
        pump(api, seen, 0.05, setpoint=hover)
        assert seen.heartbeat.custom_mode == PX4_OFFBOARD
        assert command(api, seen, mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3, setpoint=hover) == 0     # HOLD
        assert pump(api, seen, 2.0, until=lambda s: s.heartbeat.custom_mode == PX4_HOLD)
        pump(api, seen, 1.0)
        z_before = seen.local.z
        assert z_before < -0.5

        # 10 000 junk datagrams into each link, 100 at a time; after each hundred the junk
        # socket asks both links for a parameter and waits for the two answers, so the bridge
        # has read every datagram before the next hundred go (one socket, read in order):
        # nothing is left to the kernel's queue or to the flood limits, whatever the load
        rng = np.random.default_rng(7)
        jmav = mavlink.MAVLink(None, srcSystem=250, srcComponent=1)
        junk = _junk(rng, jmav, 10_000)
        ask = jmav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1).pack(jmav)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.bind(("127.0.0.1", 0))
        tx.settimeout(0.05)
        try:
            for i in range(0, len(junk), 100):
                for d in junk[i:i + 100]:
                    tx.sendto(d, api_addr)
                    tx.sendto(d, gcs_addr)
                assert _answered(tx, ask, (api_addr, gcs_addr), lambda: (pump(api, seen, 0.0),
                                                                        pump(gcs, seen_gcs, 0.0))), i
        finally:
            tx.close()
        seen.odometry.clear()
        n_hb = len(seen.heartbeat_wall)
        pump(api, seen, 1.5)
        assert len(seen.odometry) > 100, "ODOMETRY stalled"
        assert len(seen.heartbeat_wall) > n_hb, "HEARTBEAT stalled"
        hb = seen.heartbeat
        assert hb.custom_mode == PX4_HOLD and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert abs(seen.local.z - z_before) < 0.5, (z_before, seen.local.z)     # still holding
        att = seen.other["ATTITUDE"]
        assert abs(att.roll) < 0.2 and abs(att.pitch) < 0.2
        stats = bridge.stop()
    finally:
        bridge.kill()
        api.close()
        gcs.close()
    assert bridge.proc.returncode == 0
    assert stats["setpoints_refused_nonfinite"] >= 40
    assert stats["setpoint_channels_clamped"] >= 2
    assert stats["setpoints_other_group"] >= 20
    for link in ("api", "gcs"):
        assert stats[f"{link}.rx_datagrams"] >= 10_000 + 100, stats       # every junk datagram and request
        assert stats[f"{link}.rx_kernel_dropped"] == 0 and stats[f"{link}.rx_source_limited"] == 0, stats
        for key in ("rx_bad_crc", "rx_malformed", "rx_truncated", "rx_unknown_id"):
            assert stats[f"{link}.{key}"] > 100, (link, key, stats)
    n_other = sum(1 for k in range(10_000) if k % 6 == 4)
    assert stats["rx_other_system"] >= 2 * n_other + 20
    assert stats["failsafes"] == 0 and stats["armed"] is True and stats["mode"] == "HOLD"


def _lockstep_run(n_steps: int = 700) -> list[tuple]:
    """Drive a --lockstep bridge: one setpoint per ODOMETRY; returns (time_usec, x, y, z, vz, q0) per step."""
    conn, port = client()
    bridge = BridgeProcess("--api-url", f"udpout:127.0.0.1:{port}", "--gcs-url", "none", "--lockstep",
                           "--lockstep-timeout", "2.0")
    seen = Seen()
    rows = []
    try:
        assert pump(conn, seen, 10.0, until=lambda s: len(s.odometry) >= 1), "no ODOMETRY at t = 0"
        assert seen.odometry[-1][1].time_usec == 0
        for k in range(n_steps):
            if k == 5:
                assert command(conn, seen, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
            if k == 300:       # 1.2 s of simulated setpoints
                assert command(conn, seen, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
            u = 0.0 if k < 300 else 0.78
            n0 = len(seen.odometry)
            conn.mav.set_actuator_control_target_send(0, 0, 1, 1, [u] * 4 + [0.0] * 4)
            assert pump(conn, seen, 2.0, until=lambda s, n0=n0: len(s.odometry) > n0), f"no ODOMETRY after setpoint {k}"
            o = seen.odometry[-1][1]
            rows.append((o.time_usec, o.x, o.y, o.z, o.vz, o.q[0]))
        bridge.stop()
    finally:
        bridge.kill()
        conn.close()
    return rows


def test_lockstep_one_period_per_setpoint_and_deterministic():
    a = _lockstep_run()
    assert [r[0] for r in a] == [4000 * (k + 1) for k in range(len(a))]
    z = [r[3] for r in a]
    assert z[-1] < z[299] - 0.5          # 1.6 s at 0.78 climbs
    b = _lockstep_run()
    assert a == b
