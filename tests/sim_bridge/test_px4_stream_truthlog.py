"""The TCP MAVLink framing of the PX4 link, and the truth log (read back with the project's reader)."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sim_bridge.px4.stream import StreamParser  # noqa: E402


def _packets(n: int = 30) -> list[bytes]:
    mav = mavlink.MAVLink(None, 3, 1)
    rnd = random.Random(0)
    out = []
    for i in range(n):
        if i % 3 == 0:
            m = mav.hil_actuator_controls_encode(i, [rnd.random() for _ in range(16)], 129, 1)
        elif i % 3 == 1:
            m = mav.heartbeat_encode(2, 12, 129, 0, 4)
        else:
            m = mav.command_long_encode(0, 0, 511, 0, 115, 5000, 0, 0, 0, 0, 0)
        out.append(m.pack(mav))
    return out


def _ids(msgs):
    return [(m.get_type(), m.get_seq()) for m in msgs]


def test_split_anywhere_gives_what_pymavlink_gives():
    pk = _packets()
    stream = b"".join(pk)
    reference = mavlink.MAVLink(None).parse_buffer(stream)
    for chunk in (1, 2, 7, 13, 64, len(stream)):
        sp = StreamParser()
        got = []
        for i in range(0, len(stream), chunk):
            got += sp.feed(stream[i:i + chunk])
        assert _ids(got) == _ids(reference)
        assert [m.to_dict() for m in got] == [m.to_dict() for m in reference]
        assert sp.stats["rx_junk_bytes"] == 0 and sp.pending == 0


def test_junk_bad_crc_and_false_magic_bytes_are_skipped_and_counted():
    pk = _packets(6)
    rnd = random.Random(5)
    junk = bytes(rnd.randrange(256) for _ in range(500))
    bad = bytearray(pk[1])
    bad[-1] ^= 0xFF                                        # CRC broken
    v1 = mavlink.MAVLink(None, 3, 1)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    hb1 = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    hb1_bytes = bytes(hb1.pack(v1, force_mavlink1=True))
    stream = junk + pk[0] + bytes(bad) + pk[2] + b"\xfd\x09\x00" + pk[3] + hb1_bytes + junk + pk[4]
    sp = StreamParser()
    got = []
    for i in range(0, len(stream), 11):
        got += sp.feed(stream[i:i + 11])
    types = [m.get_type() for m in got]
    assert types == ["HIL_ACTUATOR_CONTROLS", "COMMAND_LONG", "HIL_ACTUATOR_CONTROLS", "HEARTBEAT",
                     "HEARTBEAT"]
    assert sp.stats["rx_msgs"] == 5 and sp.stats["rx_bad_packets"] >= 1
    assert sp.stats["rx_junk_bytes"] >= 1000 + 3 + len(bad)


def test_truth_log_round_trip(tmp_path):
    from sanm_companion.config.vehicle_file import load_vehicle
    from sanm_companion.logs.reader import read_tlog
    from sim_bridge.truth_log import TruthLogWriter
    from sim_bridge.vehicle import JSBSimQuad

    path = tmp_path / "truth.tlog"
    rows = []
    with JSBSimQuad(load_vehicle("iris"), physics_rate_hz=1000.0, on_ground=False,
                    initial_position_ned_m=(1.0, -2.0, -3.0)) as q, TruthLogWriter(path, rate_hz=50.0, sysid=4) as log:
        for _k in range(500):                                     # 2 s at 250 Hz steps
            tr = q.truth()
            if log.maybe_write(tr):
                rows.append((tr.t_s, tr.x_ned_m.copy(), tr.v_ned_m_s.copy()))
            q.step(np.full(4, q.hover_cmd * 0.9), 4)
    assert log.records == len(rows) == 100                      # every 20 ms of simulation time
    tlog = read_tlog(path)
    assert not tlog.report.damaged
    tab = tlog.table("DEBUG_FLOAT_ARRAY.TRUTH")
    assert np.allclose(tab["t_s"], [r[0] for r in rows]) and np.allclose(tab["t_log_s"], tab["t_s"])
    assert np.allclose([list(v) for v in tab["x_ned_m"]], [r[1] for r in rows], atol=1e-6)
    assert np.allclose([list(v) for v in tab["v_ned_m_s"]], [r[2] for r in rows], atol=1e-6)
    assert set(tab["src_system"]) == {4}
    assert rows[-1][1][2] > -3.0                                # 0.9 x hover thrust: it sank


def test_truth_log_rate_must_be_positive(tmp_path):
    from sim_bridge.truth_log import TruthLogWriter

    with pytest.raises(ValueError, match="rate must be > 0"):
        TruthLogWriter(tmp_path / "x.tlog", rate_hz=0.0)
